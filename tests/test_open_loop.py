import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType

from torchrl_oat import keys
from torchrl_oat.agent import ChunkAgent, TokenAgent
from torchrl_oat.chunk_policy import ChunkPolicy
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.open_loop import open_loop_error
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.tokenizers.factory import build_tokenizer
from torchrl_oat.transforms import OATTokenize

TASKS = ["coffee-pull-v3", "box-close-v3"]
UNITS = ActionNormalizer(-2 * torch.ones(4), 2 * torch.ones(4))  # the units the errors are measured in


def windows(n=12):
    g = torch.Generator().manual_seed(0)
    hist = torch.randn(n, 2, 39, generator=g)
    hist[:, 0, 0] = torch.arange(n)  # the window's index, for the oracle below
    return TensorDict({keys.OBS_HISTORY: hist, keys.TASK: torch.eye(2)[torch.arange(n) % 2],
                       keys.ACTION_CHUNK_KEY: torch.rand(n, 32, 4, generator=g) * 2 - 1}, [n])


def token_agent(kind="oat"):
    torch.manual_seed(0)
    tok = build_tokenizer(kind, ActionNormalizer(-torch.ones(4), torch.ones(4)), 32,
                          **({"width": 32} if kind == "oat" else {})).eval()
    policy = TokenPolicy(obs_dim=39, num_tasks=2, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens, width=32,
                         depth=1).eval()
    return TokenAgent(tok, policy, suite="metaworld", tasks=TASKS, num_exec=8)


class Oracle(TensorDictModuleBase):
    """Writes the demo's own ids (looked up by the window index in the observation), cut to ``prefix``."""

    in_keys, out_keys = [keys.OBS_HISTORY], [keys.ACTION_TOKENS_KEY]

    def __init__(self, ids, prefix):
        super().__init__()
        self.ids, self.prefix = ids, prefix

    def forward(self, td):
        index = td.get(keys.OBS_HISTORY)[:, 0, 0].long()
        return td.set(keys.ACTION_TOKENS_KEY, self.ids[index][:, : self.prefix])


def test_an_agent_that_writes_the_demo_ids_has_only_the_code_error():
    agent, w = token_agent(), windows()
    ids = OATTokenize(agent.tokenizer)(w.clone()).get(keys.ACTION_TOKENS_KEY)
    agent.actor = lambda prefix=None, greedy_after=None: Oracle(ids, prefix or 8)
    for k in (2, 8):
        err = open_loop_error(agent, w, normalizer=UNITS, prefix=k)
        assert err["executed_mse"] == pytest.approx(err["code_executed_mse"], rel=1e-5)
        assert err["chunk_mse"] == pytest.approx(err["code_chunk_mse"], rel=1e-5)
        assert err["choice_executed_mse"] < 1e-10
        assert err["id_agreement"] == [1.0] * k and err["prefix_agreement"] == [1.0] * k
        assert err["windows"] == 12


def test_the_errors_of_a_sampling_policy_are_consistent_and_seeded():
    agent, w = token_agent("bin"), windows()  # every id moves Bin's chunk
    before = torch.get_rng_state()
    err = open_loop_error(agent, w, normalizer=UNITS, seed=3, batch=5)  # batches of 5, 5, 2
    assert torch.equal(torch.get_rng_state(), before), "the global RNG is left as it was"
    assert err == open_loop_error(agent, w, normalizer=UNITS, seed=3, batch=5)
    assert err["executed_mse"] != open_loop_error(agent, w, normalizer=UNITS, seed=4, batch=5)["executed_mse"]
    assert len(err["id_agreement"]) == 128
    assert all(a >= b for a, b in zip(err["prefix_agreement"], err["prefix_agreement"][1:], strict=False))
    assert all(p <= i for p, i in zip(err["prefix_agreement"], err["id_agreement"], strict=True))
    assert err["chunk_mse"] > 0 and err["executed_mse"] > 0
    greedy = [open_loop_error(agent, w, normalizer=UNITS, exploration=ExplorationType.DETERMINISTIC, seed=s)
              for s in (0, 1)]
    assert greedy[0] == greedy[1], "argmax ids do not depend on the seed"


def test_the_errors_are_in_the_given_units():
    agent, w = token_agent("bin"), windows()  # Bin decodes a chunk in [-1, 1] almost exactly
    wide = open_loop_error(agent, w, normalizer=UNITS, seed=0)
    narrow = open_loop_error(agent, w, normalizer=ActionNormalizer(-torch.ones(4), torch.ones(4)), seed=0)
    assert narrow["executed_mse"] == pytest.approx(4 * wide["executed_mse"], rel=1e-4)
    assert wide["code_executed_mse"] < 1e-4


def test_a_chunk_agent_has_no_code_or_id_figures():
    torch.manual_seed(0)
    policy = ChunkPolicy(obs_dim=39, num_tasks=2, action_normalizer=ActionNormalizer(-torch.ones(4), torch.ones(4)),
                         horizon=32, width=32).eval()
    agent = ChunkAgent(policy, suite="metaworld", tasks=TASKS, num_exec=8)
    err = open_loop_error(agent, windows(), normalizer=UNITS)
    assert set(err) == {"executed_mse", "chunk_mse", "windows"} and err["executed_mse"] > 0
    with pytest.raises(ValueError, match="prefix must be None"):
        open_loop_error(agent, windows(), normalizer=UNITS, prefix=2)


def test_bad_input_is_refused_by_name():
    agent = token_agent()
    with pytest.raises(ValueError, match="at least one window"):
        open_loop_error(agent, windows()[:0], normalizer=UNITS)
    with pytest.raises(ValueError, match="lack"):
        open_loop_error(agent, windows().exclude(keys.ACTION_CHUNK_KEY), normalizer=UNITS)
    with pytest.raises(ValueError, match="prefix"):
        open_loop_error(agent, windows(), normalizer=UNITS, prefix=9)


def test_position_costs_follow_where_each_id_sits_in_the_chunk():
    """Bin ids are one (step, dimension) bin each, 4 per step: a wrong id among the first 8 steps' 32 costs only the
    executed part, a later one only the tail; an untrained policy rarely draws the demo's id."""
    from torchrl_oat.open_loop import position_costs

    agent = token_agent("bin")
    w = windows()
    costs = position_costs(agent, w, normalizer=UNITS, seed=1, batch=5)
    assert costs["windows"] == 12 and len(costs["agreement"]) == 128
    executed, tail = torch.tensor(costs["executed_cost"]), torch.tensor(costs["tail_cost"])
    assert (executed[:32] > 0).any() and (executed[32:] == 0).all() and (tail[:32] == 0).all() and (tail[32:] > 0).any()
    assert max(costs["agreement"]) < 0.5 and costs == position_costs(agent, w, normalizer=UNITS, seed=1, batch=5)
    with pytest.raises(ValueError, match="fixed-length ids"):
        position_costs(ChunkAgent(ChunkPolicy(obs_dim=39, num_tasks=2, horizon=32, action_dim=4), suite="metaworld",
                                  tasks=TASKS, num_exec=8), w, normalizer=UNITS)


def test_first_id_attribution_splits_the_error_at_the_first_id():
    from torchrl_oat.open_loop import first_id_attribution

    agent, w = token_agent(), windows()
    drawn = first_id_attribution(agent, w, normalizer=UNITS, seed=2, batch=5)
    again = first_id_attribution(agent, w, normalizer=UNITS, seed=2, batch=5)
    assert drawn == pytest.approx(again, nan_ok=True, rel=0, abs=0) and drawn["windows"] == 12
    assert drawn["first_agreement"] < 1.0 and drawn["executed_mse_first_wrong"] > 0
    # an agent that writes the demo's ids: every swap is the demo's own decoding, and no window is wrong
    ids = OATTokenize(agent.tokenizer)(w.clone()).get(keys.ACTION_TOKENS_KEY)
    agent.actor = lambda prefix=None, greedy_after=None: Oracle(ids, 8)
    exact = first_id_attribution(agent, w, normalizer=UNITS)
    floor = open_loop_error(agent, w, normalizer=UNITS)["code_executed_mse"]
    assert exact["first_agreement"] == 1.0 and exact["executed_mse_first_wrong"] != exact["executed_mse_first_wrong"]
    for name in ("executed_mse", "first_only_mse", "demo_first_mse", "executed_mse_first_right"):
        assert exact[name] == pytest.approx(floor, rel=1e-5)
    with pytest.raises(ValueError, match="fixed-length ids"):
        first_id_attribution(ChunkAgent(ChunkPolicy(obs_dim=39, num_tasks=2, horizon=32, action_dim=4),
                                        suite="metaworld", tasks=TASKS, num_exec=8), w, normalizer=UNITS)
