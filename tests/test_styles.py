import pytest
import torch
from tensordict import TensorDict

from torchrl_oat import keys
from torchrl_oat.demos import episode_style, generate_demos
from torchrl_oat.envs import episode_seed, make_env
from torchrl_oat.experts import make_expert
from torchrl_oat.experts.styles import StyledExpert, chunk_spread


@pytest.mark.parametrize("task", ["coffee-pull", "box-close"])
def test_every_style_succeeds_and_the_styles_differ_from_one_start(task):
    env = make_env("metaworld", task, seed=0, max_steps=200, success_hold=5)
    expert = StyledExpert(make_expert(env), styles=3)
    seed = episode_seed(0, 0, 0)
    chunks = []
    for style in range(3):
        td = env.reset(TensorDict({keys.RESET_SEED: torch.tensor(seed)}))
        expert.reset(style)
        traj = env.rollout(200, policy=expert, tensordict=td, auto_reset=False, break_when_any_done=True)
        assert bool(traj["next", "terminated"][-1]), f"style {style} failed {task}"
        chunks.append(traj[keys.ACTION][:16])
    for a in range(3):
        for b in range(a + 1, 3):
            assert (chunks[a] - chunks[b]).square().sum(-1).mean() > 0.5, (a, b)  # distinct first chunks
    env.close()


def test_style_zero_is_the_plain_expert_and_bad_styles_raise():
    env = make_env("metaworld", "coffee-pull", seed=0, max_steps=5)
    plain, styled = make_expert(env), StyledExpert(make_expert(env), styles=3)
    td = env.reset(TensorDict({keys.RESET_SEED: torch.tensor(7)}))
    styled.reset(0)
    assert torch.equal(plain(td.clone())[keys.ACTION], styled(td.clone())[keys.ACTION])
    with pytest.raises(ValueError, match="style must lie in"):
        styled.reset(3)
    with pytest.raises(ValueError, match="styles must be >= 1"):
        StyledExpert(plain, styles=0)
    env.close()


def test_chunk_spread_is_zero_for_copies_and_grows_with_disagreement():
    actions = torch.zeros(12, 2)
    starts, tasks = torch.tensor([0, 4, 8]), torch.zeros(3, dtype=torch.long)
    obs = torch.tensor([[0.0], [0.1], [5.0]])
    assert chunk_spread(actions, obs, starts, tasks, horizon=4) == 0.0
    actions[4:8] = 1.0  # episode 1 (nearest to episode 0) acts differently
    assert chunk_spread(actions, obs, starts, tasks, horizon=4) == pytest.approx(2.0)  # each nearest pair: 1 in 2 dims
    with pytest.raises(ValueError, match="two episodes of one task"):
        chunk_spread(actions, obs, starts, torch.arange(3), horizon=4)


def test_multimodal_demos_record_styles_and_are_more_spread(tmp_path):
    kwargs = dict(episodes=6, seed=3, progress=False)
    plain = generate_demos("metaworld", ["coffee-pull"], out=tmp_path / "plain", **kwargs)
    multi = generate_demos("metaworld", ["coffee-pull"], out=tmp_path / "multi", styles=3, **kwargs)
    first = multi.data["step"] == 0
    seeds = multi.data[keys.RESET_SEED][first].tolist()
    assert multi.data[keys.STYLE][first].tolist() == [episode_style(s, 3) for s in seeds]
    assert multi.meta["styles"] == 3 and set(multi.meta["expert_success_by_style"]["coffee-pull-v3"]) <= {"0", "1", "2"}
    assert multi.meta["chunk_spread"] > 3 * plain.meta["chunk_spread"]
    assert plain.data[keys.STYLE].eq(0).all()
    with pytest.raises(ValueError, match="built for metaworld"):
        generate_demos("robosuite", ["lift"], out=tmp_path / "rs", styles=2, **kwargs)
