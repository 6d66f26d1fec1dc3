"""Evaluation envs, closed-loop success over fixed episodes, latency."""

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, check_env_specs

from torchrl_oat import keys
from torchrl_oat.envs import make_env
from torchrl_oat.evaluation import decision_latency, evaluate_policy, make_eval_env
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.tokenizers import BinTokenizer
from torchrl_oat.tokenizers.factory import build_tokenizer

TASKS = ["coffee-pull", "box-close"]


def test_eval_env_history_is_per_simulator_step():
    env = make_eval_env("metaworld", "coffee-pull", tasks=["coffee-pull"], tokenizer=None, horizon=8, action_dim=4,
                        num_exec=4)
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
    env = make_eval_env("metaworld", "coffee-pull", tasks=["coffee-pull"], tokenizer=tok, horizon=32, action_dim=4,
                        num_tokens=2)
    assert env.full_action_spec[keys.ACTION_TOKENS_KEY].shape == (2,)
    check_env_specs(env)


def policy_for(tok):
    torch.manual_seed(0)
    return TokenPolicy(obs_dim=39, num_tasks=len(TASKS), vocab_size=tok.vocab_size, num_tokens=tok.num_tokens,
                       width=32, depth=1)


def test_evaluate_policy_is_reproducible_over_fixed_episodes():
    tok = build_tokenizer("oat", ActionNormalizer(-torch.ones(4), torch.ones(4)), 32, width=32)
    policy = policy_for(tok)
    kwargs = dict(tokenizer=tok, episodes_per_task=3, num_envs=4, max_steps=40, progress=False,
                  exploration=ExplorationType.DETERMINISTIC)
    a = evaluate_policy(policy, "metaworld", TASKS, num_tokens=2, **kwargs)
    b = evaluate_policy(policy, "metaworld", TASKS, num_tokens=2, parallel=False, **kwargs)
    assert a["episodes"] == 6 and set(a["success_by_task"]) == {"coffee-pull-v3", "box-close-v3"}
    assert a["success_by_task"] == b["success_by_task"] and a["env_steps"] == b["env_steps"]
    assert 0 < a["env_steps"] <= 6 * 40 and a["env_steps"] / 16 <= a["decisions"] <= 6 * 3
    assert not hasattr(policy, "default_num_tokens")  # k is an argument, not state


def test_decision_latency_is_measured():
    tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=4)
    policy = policy_for(tok)
    obs = TensorDict({keys.OBS_HISTORY: torch.zeros(1, 2, 39), keys.TASK: torch.ones(1, 2) / 2}, [1])
    assert decision_latency(policy, tok, obs, repeats=3) > 0
