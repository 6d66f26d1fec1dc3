"""Evaluation envs, closed-loop success over fixed episodes, latency."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, check_env_specs

from torchrl_oat import keys
from torchrl_oat.agent import ChunkAgent, TokenAgent
from torchrl_oat.chunk_policy import ChunkPolicy
from torchrl_oat.envs import make_env
from torchrl_oat.evaluation import EVAL_SEED, evaluate_agent, make_eval_env
from torchrl_oat.latency import decision_latency
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.tokenizers import BinTokenizer
from torchrl_oat.tokenizers.factory import build_tokenizer
from torchrl_oat.transforms import ExecuteChunk

TASKS = ["coffee-pull", "box-close"]


def test_eval_env_history_is_per_simulator_step():
    env = make_eval_env("metaworld", "coffee-pull", tasks=["coffee-pull"],
                        transform=lambda: ExecuteChunk(8, 4, num_exec=4))
    check_env_specs(env)
    td = env.reset(TensorDict({keys.RESET_SEED: torch.tensor(7)}))
    assert torch.equal(td[keys.OBS_HISTORY][0], td[keys.OBS_HISTORY][1])  # padded with the first observation
    chunk = torch.rand(8, 4) * 2 - 1
    out = env.step(td.set(keys.ACTION_CHUNK_KEY, chunk))["next"]
    plain = make_env("metaworld", "coffee-pull")
    p = plain.reset(TensorDict({keys.RESET_SEED: torch.tensor(7)}))
    seen = [p[keys.OBS]]
    for action in chunk[:4]:
        p = plain.step(p.set(keys.ACTION, action))["next"]
        seen.append(p[keys.OBS])
    torch.testing.assert_close(out[keys.OBS_HISTORY], torch.stack(seen[-2:]))
    assert out["step_count"].item() == 4


def test_prefix_env_declares_k_ids():
    tok = build_tokenizer("oat", ActionNormalizer(-torch.ones(4), torch.ones(4)), 32, width=32)
    agent = TokenAgent(tok, policy_for(tok, tasks=["coffee-pull"]), suite="metaworld", tasks=["coffee-pull"],
                       num_exec=16)
    env = agent.make_env("coffee-pull", prefix=2)
    assert env.full_action_spec[keys.ACTION_TOKENS_KEY].shape == (2,)
    check_env_specs(env)


def policy_for(tok, tasks=TASKS):
    torch.manual_seed(0)
    return TokenPolicy(obs_dim=39, num_tasks=len(tasks), vocab_size=tok.vocab_size, num_tokens=tok.num_tokens,
                       width=32, depth=1)


def test_evaluate_agent_is_reproducible_over_fixed_episodes():
    tok = build_tokenizer("oat", ActionNormalizer(-torch.ones(4), torch.ones(4)), 32, width=32)
    policy = policy_for(tok)
    agent = TokenAgent(tok, policy, suite="metaworld", tasks=TASKS, num_exec=16)
    kwargs = dict(episodes_per_task=3, num_envs=4, max_steps=40, progress=False,
                  exploration=ExplorationType.DETERMINISTIC)
    a = evaluate_agent(agent, prefix=2, **kwargs)
    b = evaluate_agent(agent, prefix=2, parallel=False, **kwargs)
    assert a["episodes"] == 6 and set(a["success_by_task"]) == {"coffee-pull-v3", "box-close-v3"}
    assert a["success_by_task"] == b["success_by_task"] and a["env_steps"] == b["env_steps"]
    assert 0 < a["env_steps"] <= 6 * 40 and a["env_steps"] / 16 <= a["decisions"] <= 6 * 3
    assert not hasattr(policy, "default_num_tokens")  # k is an argument, not state


def test_a_sampled_evaluation_depends_on_its_seed_not_on_what_ran_before():
    """Sampled ids come from a generator seeded by the evaluation's seed, and the caller's state is restored."""
    tok = build_tokenizer("oat", ActionNormalizer(-torch.ones(4), torch.ones(4)), 32, width=32)
    agent = TokenAgent(tok, policy_for(tok), suite="metaworld", tasks=TASKS, num_exec=16)
    kwargs = dict(episodes_per_task=2, num_envs=2, max_steps=48, progress=False, parallel=False)
    torch.manual_seed(1)
    a = evaluate_agent(agent, **kwargs)
    after = torch.rand(3)
    torch.manual_seed(2)
    b = evaluate_agent(agent, **kwargs)
    torch.manual_seed(1)
    c = evaluate_agent(agent, seed=1, **kwargs)
    assert a["return_by_task"] == b["return_by_task"] and a["tokens_by_decision"] == b["tokens_by_decision"]
    assert a["return_by_task"] != c["return_by_task"], "another seed samples other ids (and other episodes)"
    assert torch.equal(torch.rand(3), after), "the caller's generator continues as if nothing ran"
    assert (a["sampling_seed"], c["sampling_seed"]) == (EVAL_SEED, EVAL_SEED + 1), "each records its seed"


def test_greedy_after_zero_evaluates_as_the_argmax_and_all_ids_as_sampling():
    tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=16)  # every id moves the arm
    agent = TokenAgent(tok, policy_for(tok), suite="metaworld", tasks=TASKS, num_exec=16)
    kwargs = dict(episodes_per_task=2, num_envs=2, max_steps=48, progress=False, parallel=False)
    argmax = evaluate_agent(agent, exploration=ExplorationType.DETERMINISTIC, **kwargs)
    sampled = evaluate_agent(agent, **kwargs)
    assert evaluate_agent(agent, greedy_after=0, **kwargs)["return_by_task"] == argmax["return_by_task"]
    assert evaluate_agent(agent, greedy_after=64, **kwargs)["return_by_task"] == sampled["return_by_task"]
    assert argmax["return_by_task"] != sampled["return_by_task"]


def test_decision_latency_is_measured():
    tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=4)
    policy = policy_for(tok)
    obs = TensorDict({keys.OBS_HISTORY: torch.zeros(1, 2, 39), keys.TASK: torch.ones(1, 2) / 2}, [1])
    agent = TokenAgent(tok, policy, suite="metaworld", tasks=TASKS, num_exec=4)
    assert decision_latency(agent, obs, repeats=3) > 0
    assert set(obs.keys(True, True)) == {keys.OBS_HISTORY, keys.TASK}  # the caller's observation is left alone
    chunk = ChunkPolicy(obs_dim=39, num_tasks=2, horizon=4, action_dim=4, width=32).eval()
    assert decision_latency(ChunkAgent(chunk, suite="metaworld", tasks=TASKS, num_exec=4), obs, repeats=3) > 0


def test_evaluate_agent_on_some_of_its_tasks_keeps_their_episodes():
    tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=8)
    agent = TokenAgent(tok, policy_for(tok), suite="metaworld", tasks=TASKS, num_exec=8)
    kwargs = dict(episodes_per_task=2, num_envs=2, max_steps=16, parallel=False, progress=False,
                  exploration=ExplorationType.DETERMINISTIC)
    both, one = evaluate_agent(agent, **kwargs), evaluate_agent(agent, ["box-close"], **kwargs)
    assert list(one["success_by_task"]) == ["box-close-v3"]
    assert one["success_by_task"]["box-close-v3"] == both["success_by_task"]["box-close-v3"]
    with pytest.raises(ValueError, match="not all in the agent's task set"):
        evaluate_agent(agent, ["stick-pull"], **kwargs)
    with pytest.raises(ValueError, match="prefix"):
        evaluate_agent(agent, prefix=3, **kwargs)
