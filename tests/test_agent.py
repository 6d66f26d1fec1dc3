import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_oat import keys
from torchrl_oat.agent import ChunkAgent, TokenAgent, load_agent
from torchrl_oat.checkpoint import write_atomic
from torchrl_oat.chunk_policy import ChunkPolicy
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.tokenizers.factory import build_tokenizer

ROOT = Path(__file__).resolve().parents[1]
TASKS = ["coffee-pull-v3", "box-close-v3"]


def token_agent(kind="oat"):
    torch.manual_seed(0)
    tok = build_tokenizer(kind, ActionNormalizer(-torch.ones(4), torch.ones(4)), 32,
                          **({"width": 32} if kind in ("oat", "oatx", "quest") else {})).eval()
    policy = TokenPolicy(obs_dim=39, num_tasks=2, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens, width=32,
                         depth=1, variable_length=tok.variable_length).eval()
    return TokenAgent(tok, policy, suite="metaworld", tasks=TASKS, num_exec=8, meta={"seed": 3})


def obs(n=5):
    g = torch.Generator().manual_seed(1)
    return TensorDict({keys.OBS_HISTORY: torch.randn(n, 2, 39, generator=g), keys.TASK: torch.eye(2)[[0, 1, 0, 1, 1]]},
                      [n])


DECIDE = """
import sys, torch
from tensordict import TensorDict
from torchrl_oat import keys
from torchrl_oat.agent import load_agent
from torchrl.envs.utils import ExplorationType, set_exploration_type
agent = load_agent(sys.argv[1])
td = TensorDict(torch.load(sys.argv[2]), [5])
with set_exploration_type(ExplorationType.DETERMINISTIC):
    out = agent.actor(prefix=2)(td)
ids = out[keys.ACTION_TOKENS_KEY]
torch.save({"ids": ids, "chunk": agent.tokenizer.decode(ids)}, sys.argv[3])
"""


def test_agent_round_trip_in_a_fresh_process_gives_identical_ids_and_chunks(tmp_path):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    agent = token_agent()
    agent.save(tmp_path / "agent.pt")
    td = obs()
    torch.save(td.to_dict(), tmp_path / "obs.pt")
    proc = subprocess.run([sys.executable, "-c", DECIDE, str(tmp_path / "agent.pt"), str(tmp_path / "obs.pt"),
                           str(tmp_path / "out.pt")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    theirs = torch.load(tmp_path / "out.pt")
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        ids = agent.actor(prefix=2)(td.clone())[keys.ACTION_TOKENS_KEY]
    assert torch.equal(theirs["ids"], ids) and ids.shape == (5, 2)
    assert torch.equal(theirs["chunk"], agent.tokenizer.decode(ids))
    loaded = load_agent(tmp_path / "agent.pt")
    assert (loaded.suite, loaded.tasks, loaded.num_exec, loaded.meta) == ("metaworld", TASKS, 8, {"seed": 3})


def test_actor_leaves_the_agent_unchanged_and_checks_the_prefix():
    agent = token_agent()
    before = {k: v.clone() for k, v in agent.policy.state_dict().items()}
    assert agent.actor(prefix=2)(obs())[keys.ACTION_TOKENS_KEY].shape == (5, 2)
    assert agent.actor()(obs())[keys.ACTION_TOKENS_KEY].shape == (5, 8)  # the default is still all K
    assert all(torch.equal(v, agent.policy.state_dict()[k]) for k, v in before.items())
    with pytest.raises(ValueError, match="1 to 8 ids"):
        agent.actor(prefix=9)
    with pytest.raises(ValueError, match="exactly"):
        token_agent("bin").actor(prefix=2)  # Bin decodes only its full length
    assert agent.actor(prefix=4, greedy_after=1).greedy_after == 1 and agent.actor(prefix=4).greedy_after is None
    from torchrl_oat.depth import ConfidenceRule

    with pytest.raises(ValueError, match="not to a depth rule"):
        agent.actor(depth=ConfidenceRule(0.5), greedy_after=1)


def test_agent_env_rolls_out_with_any_prefix_and_rejects_foreign_tasks():
    agent = token_agent()
    env = agent.make_env("coffee-pull", seed=0, prefix=2, max_steps=32)
    roll = env.rollout(3, agent.actor(prefix=2))
    assert roll[keys.ACTION_TOKENS_KEY].shape == (3, 2) and roll["next", "reward"].shape == (3, 1)
    env.close()
    with pytest.raises(ValueError, match="not one of the agent's tasks"):
        agent.make_env("stick-pull")
    assert agent.env_transform(prefix=4).num_tokens == 4
    # an agent of other observations (an earlier release's robosuite agents read 60-64 dims) is refused by size
    wide = TokenAgent(agent.tokenizer, TokenPolicy(obs_dim=64, num_tasks=2, vocab_size=agent.tokenizer.vocab_size,
                                                   num_tokens=8, width=32, depth=1), suite="metaworld", tasks=TASKS,
                      num_exec=8)
    with pytest.raises(ValueError, match="reads 64-d observations, but the metaworld envs .* write 39"):
        wide.make_env("coffee-pull")


def test_chunk_agent_has_no_prefix_and_round_trips(tmp_path):
    norm = ActionNormalizer(-torch.ones(4), torch.ones(4))
    policy = ChunkPolicy(obs_dim=39, num_tasks=2, action_normalizer=norm, horizon=32, width=32).eval()
    agent = ChunkAgent(policy, suite="metaworld", tasks=TASKS, num_exec=16)
    agent.save(tmp_path / "a.pt")
    loaded = load_agent(tmp_path / "a.pt")
    assert isinstance(loaded, ChunkAgent) and loaded.tokenizer is None and loaded.horizon == 32
    td = obs()
    chunk = keys.ACTION_CHUNK_KEY
    assert torch.equal(loaded.actor()(td.clone())[chunk], agent.actor()(td.clone())[chunk])
    with pytest.raises(ValueError, match="prefix must be None"):
        agent.actor(prefix=2)
    with pytest.raises(ValueError, match="no ids to take greedily"):
        agent.actor(greedy_after=1)


def test_bad_agents_and_old_files_are_refused(tmp_path):
    agent = token_agent()
    with pytest.raises(ValueError, match="task one-hot has 2 entries"):
        TokenAgent(agent.tokenizer, agent.policy, suite="metaworld", tasks=["coffee-pull"], num_exec=8)
    with pytest.raises(ValueError, match="num_exec must lie in"):
        TokenAgent(agent.tokenizer, agent.policy, suite="metaworld", tasks=TASKS, num_exec=33)
    old = tmp_path / "run"
    old.mkdir()
    agent.tokenizer.save(old / "tokenizer.pt")
    agent.policy.save(old / "policy.pt")
    with pytest.raises(ValueError, match="the format before agent files"):
        load_agent(old)
    with pytest.raises(ValueError, match="not a torchrl_oat agent file"):
        load_agent(old / "policy.pt")
    write_atomic({"format": "torchrl_oat.agent/0"}, tmp_path / "v0.pt")
    with pytest.raises(ValueError, match="old format 'torchrl_oat.agent/0'"):
        load_agent(tmp_path / "v0.pt")
