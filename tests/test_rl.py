"""Token-space RL: recorded log-probs, the GRPO update, groups and seeds, the fine-tuning loop."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType
from torchrl.objectives.llm import MCAdvantage

from torchrl_oat import keys
from torchrl_oat.agent import TokenAgent
from torchrl_oat.critic import make_critic
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.objectives import TokenPPOLoss, token_kl
from torchrl_oat.policy import TOKEN_LOG_PROB_KEY, TokenPolicy
from torchrl_oat.rl import (
    GROUP_KEY,
    RLConfig,
    _advantages,
    finetune,
    kept_returns,
    ppo_update,
    rollout_env,
    trajectory_stats,
)
from torchrl_oat.tokenizers import BinTokenizer, OATTokenizer

TASK = ["coffee-pull"]


@pytest.fixture
def tok():
    return BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=8, num_bins=16)


def small_policy(tok, seed=0, **kw):
    torch.manual_seed(seed)
    return TokenPolicy(obs_dim=39, num_tasks=1, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens, width=32,
                       depth=1, **kw)


def agent_of(policy, tok):
    return TokenAgent(tok, policy, suite="metaworld", tasks=TASK, num_exec=8)


def tiny_cfg(**kw):
    return RLConfig(**{"group_size": 2, "num_envs": 4, "trajs_per_iter": 4, "iterations": 1, "num_exec": 8,
                       "max_steps": 24, "parallel": False, "progress": False, **kw})


def collect(policy, tok, cfg, batches=1):
    env = rollout_env(agent_of(policy, tok), TASK, cfg)
    collector = Collector(env, policy, frames_per_batch=cfg.num_envs, total_frames=-1,
                          trajs_per_batch=cfg.trajs_per_iter, traj_format="cat",
                          exploration_type=ExplorationType.RANDOM, auto_register_policy_transforms=False)
    try:
        out = [batch for batch, _ in zip(collector, range(batches), strict=False)]
    finally:
        collector.shutdown()
    return out


@pytest.mark.parametrize("block_size", [1, 4])
def test_collected_log_probs_equal_get_dist_before_the_first_update(tok, block_size):
    """Also under block-wise decoding: RL's ratios start at 1 with b ids per forward pass."""
    policy = small_policy(tok, block_size=block_size).eval()
    cfg = tiny_cfg()
    batch = collect(policy, tok, cfg)[0]
    dist = policy.get_dist(batch)
    recomputed = dist.log_prob(batch[keys.ACTION_TOKENS_KEY])  # [N, K]
    torch.testing.assert_close(recomputed, batch[TOKEN_LOG_PROB_KEY], atol=2e-5, rtol=0)
    loss = TokenPPOLoss(policy)
    out = loss(batch.set("advantage", torch.randn(batch.numel(), 1)))
    assert abs(out["mean_ratio"].item() - 1) < 1e-4 and out["clip_fraction"].item() == 0


def bandit_batch(policy, target, size=16):
    """One-step episodes from one state; reward 1 for the sequence ``target``."""
    td = TensorDict({keys.OBS_HISTORY: torch.zeros(size, 2, 39), keys.TASK: torch.ones(size, 1)}, [size])
    td = policy(td)
    hit = (td[keys.ACTION_TOKENS_KEY] == target).all(-1, keepdim=True)
    td[GROUP_KEY] = torch.zeros(size, dtype=torch.long)
    td["next"] = TensorDict({"reward": hit.float(), "done": torch.ones(size, 1, dtype=torch.bool),
                             "terminated": torch.ones(size, 1, dtype=torch.bool)}, [size])
    return td


def test_one_grpo_update_raises_the_rewarded_sequence_probability():
    torch.manual_seed(0)
    policy = TokenPolicy(obs_dim=39, num_tasks=1, vocab_size=3, num_tokens=2, width=32, depth=1, top_k=0).eval()
    target = torch.tensor([2, 0])
    probe = TensorDict({keys.OBS_HISTORY: torch.zeros(1, 2, 39), keys.TASK: torch.ones(1, 1),
                        keys.ACTION_TOKENS_KEY: target[None]}, [1])

    def log_prob():
        with torch.no_grad():
            return policy.get_dist(probe).log_prob(target[None]).sum().item()

    batch = bandit_batch(policy, target)
    assert 0 < batch["next", "reward"].sum() < 16  # the target is sampled, and not only the target
    data = MCAdvantage(16, prompt_key=GROUP_KEY, trajectory_return="sum").inv(batch)
    assert data is not None and data["advantage"].shape == (16, 1)
    before = log_prob()
    loss = TokenPPOLoss(policy)
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-2)
    figures = ppo_update(loss, optimizer, data, RLConfig(epochs=1, minibatch=16))
    assert figures["updates"] == 1
    assert log_prob() > before + 0.05


def test_group_members_start_from_the_same_state(tok):
    policy = small_policy(tok)
    cfg = tiny_cfg(group_size=2, num_envs=4)
    env = rollout_env(agent_of(policy, tok), TASK, cfg)
    try:
        for _ in range(2):  # every member draws the same sequence of reset seeds
            td = env.reset()
            seeds, obs = td[GROUP_KEY], td[keys.OBS]
            assert seeds[0] == seeds[1] and seeds[2] == seeds[3] and seeds[0] != seeds[2]
            assert torch.equal(obs[0], obs[1]) and torch.equal(obs[2], obs[3]) and not torch.equal(obs[0], obs[2])
        assert rollout_env(agent_of(policy, tok), TASK, cfg, start=1).reset()[GROUP_KEY][0] != seeds[0]
    finally:
        env.close()
    ppo = rollout_env(agent_of(policy, tok), TASK, tiny_cfg(algo="ppo", num_envs=2))
    assert ppo.reset()[GROUP_KEY].unique().numel() == 2  # PPO: independent envs
    ppo.close()


def test_groups_take_the_tasks_in_turn(tok):
    torch.manual_seed(0)
    policy = TokenPolicy(obs_dim=39, num_tasks=2, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens, width=32,
                         depth=1)
    agent = TokenAgent(tok, policy, suite="metaworld", tasks=["box-close", "coffee-pull"], num_exec=8)
    env = rollout_env(agent, agent.tasks, tiny_cfg(num_envs=2))  # one group, two tasks: they alternate
    try:
        episodes = [env.reset() for _ in range(3)]
        assert [td[keys.TASK_ID].tolist() for td in episodes] == [[0, 0], [1, 1], [0, 0]]
        assert all(td[GROUP_KEY][0] == td[GROUP_KEY][1] for td in episodes)  # the members' n-th episodes agree
        assert len({int(td[GROUP_KEY][0]) for td in episodes}) == 3
    finally:
        env.close()
    ppo = rollout_env(agent, agent.tasks, tiny_cfg(algo="ppo", num_envs=2))  # an env per task: each keeps its own
    assert [ppo.reset()[keys.TASK_ID].tolist() for _ in range(2)] == [[0, 1], [0, 1]]
    ppo.close()


def test_collected_trajectories_are_complete_and_grouped(tok):
    policy = small_policy(tok)
    cfg = tiny_cfg(trajs_per_iter=6)
    batch = collect(policy, tok, cfg)[0]
    stats = trajectory_stats(batch)
    assert stats["episodes"] == 6 and batch["next", "done"][-1].all()
    assert stats["env_steps"] == 6 * 24 and stats["decisions"] == 6 * 3  # nothing succeeds: full episodes
    assert batch["next", "reward"].abs().sum() == 0 and stats["return"] == stats["success"]  # sparse success
    data = MCAdvantage(2, prompt_key=GROUP_KEY, trajectory_return="sum").inv(batch)
    assert data is not None and data.numel() % 6 == 0  # whole groups of two 3-decision trajectories


def test_finetune_grpo_runs_checkpoints_and_resumes(tok, tmp_path):
    policy = small_policy(tok)
    cfg = tiny_cfg(iterations=2, reward="sum")  # sum: dense returns differ, so groups give updates
    ckpt = tmp_path / "rl.ckpt"
    first = finetune(agent_of(policy, tok), tiny_cfg(iterations=1, reward="sum"), checkpoint=ckpt)
    assert first["iteration"] == 1 and ckpt.exists()
    with pytest.raises(ValueError, match=r"another RL config: iterations=1 \(now 2\);"):
        finetune(agent_of(policy, tok), cfg, checkpoint=ckpt, resume=True)
    record = finetune(agent_of(small_policy(tok), tok), cfg, checkpoint=tmp_path / "b.ckpt")
    resumed = finetune(agent_of(small_policy(tok), tok), cfg, checkpoint=tmp_path / "b.ckpt", resume=True)
    assert resumed["iteration"] == record["iteration"] == 2 and resumed["history"] == record["history"]
    assert record["history"][-1]["updates"] >= 1 and record["env_steps"] == 8 * 24


def test_a_run_resumes_on_another_collection_engine(tok, tmp_path):
    policy = small_policy(tok)
    ckpt = tmp_path / "rl.ckpt"
    first = finetune(agent_of(policy, tok), tiny_cfg(iterations=1, reward="sum"), checkpoint=ckpt)
    moved = tiny_cfg(iterations=1, reward="sum", collector="multiproc", workers=2, progress=True)
    again = finetune(agent_of(policy, tok), moved, checkpoint=ckpt, resume=True)  # how it collects may change
    assert again["iteration"] == 1 and again["history"] == first["history"]


def test_finetune_ppo_on_a_prefix_with_evaluations():
    torch.manual_seed(0)
    oat = OATTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), 8, num_tokens=4, width=32, heads=2,
                       encoder_depth=1, decoder_depth=1).eval()
    policy = small_policy(oat)
    calls = []
    record = finetune(agent_of(policy, oat), tiny_cfg(algo="ppo", reward="sum", iterations=2, num_tokens=2),
                      evaluate=lambda p: calls.append(p.prefix) or 0.5, eval_every=1)
    assert [e["success"] for e in record["evals"]] == [0.5, 0.5] and calls == [2, 2]  # acting with k = 2
    assert "loss_critic" in record["history"][0] and record["history"][0]["updates"] >= 1


def test_bad_configs_raise(tok):
    with pytest.raises(ValueError, match="algo must be one of"):
        RLConfig(algo="sac")
    with pytest.raises(ValueError, match="group_size"):
        RLConfig(group_size=3, num_envs=16)
    with pytest.raises(ValueError, match="reward must be one of"):
        RLConfig(reward="shaped")
    with pytest.raises(ValueError, match="lr must be > 0"):
        RLConfig(lr=0.0)
    with pytest.raises(ValueError, match="num_tokens=4"):
        finetune(agent_of(small_policy(tok), tok), tiny_cfg(num_tokens=4))  # Bin has no prefixes
    with pytest.raises(ValueError, match="not all in the agent's task set"):
        finetune(agent_of(small_policy(tok), tok), tiny_cfg(), ["box-close"])


def test_each_algorithm_gets_its_own_iteration_size_and_learning_rate_unless_given():
    grpo, ppo = RLConfig(), RLConfig(algo="ppo")
    assert (grpo.trajs_per_iter, grpo.lr) == (128, 5e-5) and (ppo.trajs_per_iter, ppo.lr) == (64, 1e-4)
    assert (RLConfig(trajs_per_iter=32, lr=1e-3).trajs_per_iter, RLConfig(lr=1e-3).lr) == (32, 1e-3)


def test_kl_penalty_and_critic():
    x = torch.randn(4, 3, 7)
    assert token_kl(x, x).abs().max() < 1e-6
    policy = TokenPolicy(obs_dim=5, num_tasks=1, vocab_size=7, num_tokens=3, width=16, depth=1)
    with pytest.raises(ValueError, match="needs a reference"):
        TokenPPOLoss(policy, kl_coef=0.1)
    td = policy(TensorDict({keys.OBS_HISTORY: torch.randn(4, 2, 5), keys.TASK: torch.ones(4, 1)}, [4]))
    td["advantage"] = torch.ones(4, 1)
    other = TokenPolicy(obs_dim=5, num_tasks=1, vocab_size=7, num_tokens=3, width=16, depth=1)
    out = TokenPPOLoss(policy, reference=other, kl_coef=0.5)(td)
    assert out["kl_ref"] > 0 and torch.isclose(out["loss_kl"], 0.5 * out["kl_ref"])
    assert not any(p is q for p in TokenPPOLoss(policy, reference=other).parameters() for q in other.parameters())
    assert make_critic(policy, width=16)(td)["state_value"].shape == (4, 1)


# -- learned adaptive depth ----------------------------------------------------------------------------------
def small_oat():
    torch.manual_seed(0)
    return OATTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), 8, num_tokens=4, width=32, heads=2,
                        encoder_depth=1, decoder_depth=1).eval()


@pytest.mark.parametrize("reads", ["next", "drawn"])
def test_learned_depth_collects_ragged_ids_whose_log_probs_get_dist_recomputes(reads):
    oat = small_oat()
    policy = small_policy(oat).with_stop_head((1, 2), init=0.3, reads=reads).eval()
    batch = collect(policy, oat, tiny_cfg(trajs_per_iter=8))[0]
    ids = batch[keys.ACTION_TOKENS_KEY]
    used = (ids != keys.PAD).sum(-1)
    assert torch.equal(batch["vla_action", "depth"], used) and {1, 2, 4} <= set(used.unique().tolist())
    torch.testing.assert_close(policy.get_dist(batch).log_prob(ids), batch[TOKEN_LOG_PROB_KEY], atol=2e-5, rtol=0)
    out = TokenPPOLoss(policy)(batch.set("advantage", torch.randn(batch.numel(), 1)))
    assert abs(out["mean_ratio"].item() - 1) < 1e-4
    assert trajectory_stats(batch)["ids"] == pytest.approx(used.float().mean().item())


def test_the_token_cost_is_each_decisions_own_and_teaches_the_head_to_stop_earlier():
    torch.manual_seed(0)
    policy = TokenPolicy(obs_dim=39, num_tasks=1, vocab_size=3, num_tokens=4, width=32, depth=1,
                         top_k=0).with_stop_head((1, 2), init=0.3).eval()
    batch = bandit_batch(policy, torch.tensor([0, 0, 0, 0]), size=64)
    batch["next", "reward"] = torch.ones(64, 1)  # every decision succeeds: only the ids differ
    cost = 0.5 / 4

    def grpo(cfg):
        return MCAdvantage(64, prompt_key=GROUP_KEY, trajectory_return="sum", keep_return_bounds=kept_returns(cfg))

    assert _advantages(batch.clone(), grpo(RLConfig()), None) is None  # GRPO drops an all-success group...
    solved_out = RLConfig(token_cost=0.5, cost_solved_groups=False)
    assert _advantages(batch.clone(), grpo(solved_out), None, cost) is None  # ...also with a cost, if asked...
    mixed = batch.clone()
    mixed["next", "reward"][::2] = 0.0  # ...which still trains a group whose successes differ
    assert _advantages(mixed, grpo(solved_out), None, cost).numel() == 64
    data = _advantages(batch.clone(), grpo(RLConfig(token_cost=0.5)), None, cost)  # ...else kept for its ids
    used = (data[keys.ACTION_TOKENS_KEY] != keys.PAD).sum(-1, keepdim=True).float()
    torch.testing.assert_close(data["advantage"], -cost * (used - used.mean()))

    def mean_depth():
        torch.manual_seed(1)
        probe = TensorDict({keys.OBS_HISTORY: torch.zeros(4000, 2, 39), keys.TASK: torch.ones(4000, 1)}, [4000])
        return policy(probe)["vla_action", "depth"].float().mean().item()

    before = mean_depth()
    optimizer = torch.optim.Adam(policy.parameters(), lr=5e-2)
    ppo_update(TokenPPOLoss(policy), optimizer, data, RLConfig(epochs=4, minibatch=64))
    assert mean_depth() < before - 0.2


def test_finetune_with_a_stop_head_and_a_token_cost_resumes_only_as_started(tmp_path):
    oat = small_oat()
    head = small_policy(oat).with_stop_head((1, 2), init=0.3)
    ckpt = tmp_path / "rl.ckpt"
    bias = head.stop_head.bias.detach().clone()
    record = finetune(agent_of(head, oat), tiny_cfg(reward="sum", token_cost=0.5), checkpoint=ckpt)
    updates = record["history"][0]["updates"]
    assert updates >= 1 and record["history"][0]["train_ids"] < 4
    moved = (head.stop_head.bias.detach() - bias).abs().item()  # Adam at stop_lr: ~stop_lr per update
    assert 0.3 * RLConfig.stop_lr * updates < moved <= 1.01 * RLConfig.stop_lr * updates
    with pytest.raises(ValueError, match="stop head"):
        finetune(agent_of(small_policy(oat), oat), tiny_cfg(reward="sum", token_cost=0.5),
                 checkpoint=ckpt, resume=True)
    with pytest.raises(ValueError, match="the same --stop-reads"):
        finetune(agent_of(small_policy(oat).with_stop_head((1, 2), init=0.3, reads="next"), oat),
                 tiny_cfg(reward="sum", token_cost=0.5), checkpoint=ckpt, resume=True)
    with pytest.raises(ValueError, match="token_cost must be >= 0"):
        RLConfig(token_cost=-1.0)
