import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_oat.envs import make_env
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers import BinTokenizer, FASTTokenizer, OATTokenizer
from torchrl_oat.transforms import OATDetokenize, OATTokenize

H = 8


def bin_tok(dim=4, low=-1.0, high=1.0):
    return BinTokenizer(ActionNormalizer(torch.full((dim,), low), torch.full((dim,), high)), horizon=H)


def oat_tok(dim=4):
    torch.manual_seed(0)
    tok = OATTokenizer(ActionNormalizer(-torch.ones(dim), torch.ones(dim)), H, num_tokens=4, width=32, heads=2,
                       encoder_depth=1, decoder_depth=1).eval()
    with torch.no_grad():
        for p in tok.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    return tok


def mw_env(tok, num_exec=4, max_steps=200, **kwargs):
    return make_env("metaworld", "box-close", seed=0, max_steps=max_steps, **kwargs).append_transform(
        OATDetokenize(tok, num_exec=num_exec))


def constant_ids(tok, value):
    return torch.full((tok.num_tokens,), value, dtype=torch.long)


# -- OATTokenize -------------------------------------------------------------------------------------
def test_tokenize_standalone_compose_and_replay_buffer():
    tok = bin_tok()
    chunk = torch.rand(5, H, 4) * 2 - 1
    td = TensorDict({("vla_action", "chunk"): chunk}, [5])
    expected = tok.encode(chunk)
    assert torch.equal(OATTokenize(tok)(td.clone())["vla_action", "tokens"], expected)
    assert torch.equal(Compose(OATTokenize(tok))(td.clone())["vla_action", "tokens"], expected)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(5), batch_size=5, transform=OATTokenize(tok))
    rb.extend(td)
    sample = rb.sample()
    assert torch.equal(sample["vla_action", "tokens"], tok.encode(sample["vla_action", "chunk"]))
    assert not sample["vla_action", "tokens"].requires_grad


# -- OATDetokenize: specs ------------------------------------------------------------------------------
@pytest.mark.parametrize("make_tok", [bin_tok, oat_tok])
def test_detokenize_specs(make_tok):
    tok = make_tok()
    env = mw_env(tok)
    check_env_specs(env)
    spec = env.full_action_spec["vla_action", "tokens"]
    assert spec.dtype == torch.long and spec.shape == (tok.num_tokens,) and spec.space.n == tok.vocab_size
    assert "action" not in env.full_action_spec.keys()
    assert env.full_observation_spec["vla_action", "chunk"].shape == (H, 4)
    assert env.full_reward_spec["reward"].shape == (1,)


# -- OATDetokenize: semantics ------------------------------------------------------------------------------
def test_one_outer_step_executes_num_exec_steps_and_sums_rewards():
    tok = bin_tok()
    env = mw_env(tok, num_exec=4)
    base = make_env("metaworld", "box-close", seed=0)
    td = env.reset()
    base_td = base.reset(TensorDict({"reset_seed": td["reset_seed"]}))
    td["vla_action", "tokens"] = constant_ids(tok, 200)
    out = env.step(td)
    chunk = out["next", "vla_action", "chunk"]
    assert chunk.shape == (H, 4) and torch.allclose(chunk, tok.decode(constant_ids(tok, 200)[None])[0])
    rewards = []
    for a in chunk[:4]:
        base_td["action"] = a
        base_td = base.step(base_td)
        rewards.append(base_td["next", "reward"])
        base_td = base_td["next"]
    assert torch.allclose(out["next", "reward"], torch.stack(rewards).sum(0))
    assert torch.equal(out["next", "observation"], base_td["observation"])
    assert env.base_env.step_count == 4


def test_episode_ending_inside_a_chunk_stops_there():
    tok = bin_tok()
    env = mw_env(tok, num_exec=4, max_steps=6)
    td = env.reset()
    td["vla_action", "tokens"] = constant_ids(tok, 128)
    first = env.step(td)
    assert not first["next", "done"].item()
    second = env.step(first["next"].set(("vla_action", "tokens"), constant_ids(tok, 128)))
    assert second["next", "done"].item() and second["next", "truncated"].item()
    assert env.base_env.step_count == 6, "the last 2 of the chunk's 4 actions are not executed"
    assert torch.isfinite(second["next", "reward"]).all() and second["next", "reward"].abs().sum() > 0


def test_success_if_any_executed_step_succeeded():
    from torchrl_oat.experts import make_expert

    tok = bin_tok()
    base = make_env("metaworld", "coffee-pull", seed=0)
    expert = make_expert(base)
    traj = base.rollout(200, policy=expert, break_when_any_done=False)
    first = int(traj["next", "success"].squeeze(-1).float().argmax())
    assert traj["next", "success"][first] and first > 4
    # replay the expert's actions through the transform, 4 per decision; the decision holding `first` succeeds
    env = make_env("metaworld", "coffee-pull", seed=0).append_transform(OATDetokenize(tok, num_exec=4))
    td = env.reset(TensorDict({"reset_seed": traj["reset_seed"][0]}))
    actions = traj["action"]
    for d in range(first // 4 + 1):
        chunk = torch.cat([actions[4 * d : 4 * d + 4], actions[4 * d + 3 : 4 * d + 4].expand(H - 4, 4)])
        td["vla_action", "tokens"] = tok.encode(chunk[None])[0]
        td = env.step(td)
        if d < first // 4:
            td = td["next"]
    assert td["next", "success"].item()


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.integers(0, 255), min_size=32, max_size=32))
def test_decoded_actions_never_leave_the_bounds(ids):
    # a normaliser wider than the env's [-1, 1]: decoded chunks must still be clipped
    tok = bin_tok(low=-3.0, high=3.0)
    env = mw_env(tok, num_exec=2)
    td = env.reset()
    td["vla_action", "tokens"] = torch.tensor(ids)
    chunk = env.step(td)["next", "vla_action", "chunk"]
    assert chunk.dtype == torch.float32 and chunk.min() >= -1.0 and chunk.max() <= 1.0


def test_bad_ids_and_mismatched_tokenizer():
    tok = oat_tok()
    env = mw_env(tok)
    td = env.reset()
    td["vla_action", "tokens"] = torch.full((4,), 1000)
    with pytest.raises(ValueError, match=r"lie in \[0, 1000\)"):
        env.step(td)
    td["vla_action", "tokens"] = torch.zeros(5, dtype=torch.long)
    with pytest.raises(ValueError, match="1 to 4 ids"):
        env.step(td)
    with pytest.raises(ValueError, match="action dim is 7"):
        check_env_specs(mw_env(bin_tok(dim=7)))
    with pytest.raises(ValueError, match="num_exec"):
        OATDetokenize(tok, num_exec=H + 1)


def test_prefix_ids_drive_the_env():
    tok = oat_tok()
    env = mw_env(tok)
    td = env.reset()
    td["vla_action", "tokens"] = torch.tensor([3, 7])
    out = env.step(td)
    assert torch.allclose(out["next", "vla_action", "chunk"], tok.decode(torch.tensor([[3, 7]]))[0].clamp(-1, 1))


def test_fast_failure_holds_still_and_is_counted():
    g = torch.Generator().manual_seed(0)
    chunks = torch.cumsum(torch.randn(300, H, 4, generator=g) * 0.1, dim=1).clamp(-1, 1)
    tok = FASTTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), H).fit(chunks)
    t = OATDetokenize(tok, num_exec=4)
    env = make_env("metaworld", "box-close", seed=0).append_transform(t)
    td = env.reset()
    ids = torch.full((tok.num_tokens,), -1)
    ids[0] = 1  # one token: not H * D values
    td["vla_action", "tokens"] = ids
    out = env.step(td)
    assert t.decode_failures == 1 and torch.all(out["next", "vla_action", "chunk"] == 0)


def test_from_checkpoint(tmp_path):
    tok = oat_tok()
    tok.save(tmp_path / "tok.pt")
    t = OATDetokenize.from_checkpoint(tmp_path / "tok.pt", num_exec=3)
    assert t.num_exec == 3 and t.tokenizer.num_tokens == 4


# -- every suite, batched envs ------------------------------------------------------------------------
@pytest.mark.parametrize("suite,task,dim", [("metaworld", "box-close", 4), ("robosuite", "lift", 7),
                                            ("dm_control", "cheetah-run", 6)])
def test_random_id_rollout_in_each_suite(suite, task, dim):
    env = make_env(suite, task, seed=0, max_steps=40).append_transform(OATDetokenize(bin_tok(dim), num_exec=4))
    check_env_specs(env)
    td = env.rollout(5)
    assert td["vla_action", "tokens"].shape == (5, H * dim) and torch.isfinite(td["next", "reward"]).all()


@pytest.mark.parametrize("batched", [SerialEnv, ParallelEnv])
def test_inside_serial_and_parallel_envs(batched):
    tok = bin_tok()

    def factory():
        return mw_env(tok, num_exec=4, max_steps=10)

    env = batched(2, factory)
    check_env_specs(env)
    td = env.rollout(4, break_when_any_done=False)
    assert td.shape == (2, 4) and td["next", "vla_action", "chunk"].shape == (2, 4, H, 4)
    assert td["next", "done"][:, 2].all(), "10 steps: the third decision ends inside its chunk"
    env.close()


@pytest.mark.parametrize("reward", ["sum", "success"])
def test_execute_chunk_reward_also_when_the_episode_ends_inside_the_chunk(reward):
    from torchrl_oat.transforms import ExecuteChunk

    env = make_env("metaworld", "coffee-pull", seed=0, max_steps=10, success_hold=1)
    env = env.append_transform(ExecuteChunk(8, 4, num_exec=4, reward=reward))
    td = env.rollout(5)  # 4 + 4 + 2 steps: the last decision is truncated inside its chunk
    assert td.shape == (3,) and td["next", "truncated"][-1].all()
    rewards = td["next", "reward"].squeeze(-1)
    if reward == "success":  # random chunks never succeed: no dense reward leaks, not even at the end
        assert torch.equal(rewards, torch.zeros(3))
    else:
        assert (rewards > 0).all()


def test_execute_chunk_rejects_an_unknown_reward():
    from torchrl_oat.transforms import ExecuteChunk

    with pytest.raises(ValueError, match="reward must be one of"):
        ExecuteChunk(8, 4, num_exec=4, reward="dense")


def test_oat_tokenize_declares_its_output_spec():
    from torchrl.data import Bounded, Composite, Unbounded

    from torchrl_oat.transforms import OATTokenize

    tok = BinTokenizer(ActionNormalizer(-torch.ones(2), torch.ones(2)), horizon=4)
    spec = Composite({("vla_action", "chunk"): Unbounded((3, 4, 2))}, shape=(3,))
    out = OATTokenize(tok).transform_observation_spec(spec)
    ids = out["vla_action", "tokens"]
    assert isinstance(ids, Bounded) and ids.shape == (3, tok.num_tokens) and ids.dtype == torch.long
    assert ids.is_in(tok.encode(torch.zeros(3, 4, 2)))
    assert not ids.is_in(torch.full((3, tok.num_tokens), tok.vocab_size))
