"""Adaptive depth: the rules at their extremes are fixed prefixes, ragged ids decode row by row, log-probs,
bad input, and a closed-loop evaluation that records the ids each decision used."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_oat import keys
from torchrl_oat.agent import ChunkAgent, TokenAgent
from torchrl_oat.chunk_policy import ChunkPolicy
from torchrl_oat.depth import DEPTH_KEY, AdaptiveActor, ConfidenceRule, RefinementRule, default_lengths
from torchrl_oat.evaluation import evaluate_agent
from torchrl_oat.latency import decision_latency, latency_by_depth
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.policy import LOG_PROB_KEY, PAD, TokenPolicy
from torchrl_oat.tokenizers import BinTokenizer, OATTokenizer
from torchrl_oat.tokenizers.factory import build_tokenizer

O, T, H, D = 6, 2, 8, 4


def obs(batch=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({keys.OBS_HISTORY: torch.randn(batch, 2, O, generator=g),
                       keys.TASK: torch.eye(T)[torch.arange(batch) % T]}, [batch])


@pytest.fixture(scope="module")
def tok():
    torch.manual_seed(0)
    return OATTokenizer(ActionNormalizer(-torch.ones(D), torch.ones(D)), horizon=H, width=32, heads=2).eval()


def policy(tok, **kw):
    torch.manual_seed(1)
    return TokenPolicy(obs_dim=O, num_tasks=T, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens, width=32,
                       depth=1, **kw).eval()


def decide(actor, greedy, seed=5):
    torch.manual_seed(seed)
    with set_exploration_type(ExplorationType.DETERMINISTIC if greedy else ExplorationType.RANDOM):
        return actor(obs())


def test_default_lengths():
    assert default_lengths(8) == (1, 2, 4, 8) and default_lengths(6) == (1, 2, 4, 6) and default_lengths(1) == (1,)


@pytest.mark.parametrize("greedy", [True, False])
@pytest.mark.parametrize(("rule", "k"), [(ConfidenceRule(0.0), 1), (ConfidenceRule(1.01), 8),
                                         (ConfidenceRule(math.inf, measure="entropy"), 1),
                                         (ConfidenceRule(-1.0, measure="entropy"), 8),
                                         (ConfidenceRule(0.0, stop_when="uncertain"), 8),
                                         (ConfidenceRule(1.01, stop_when="uncertain"), 1),
                                         (ConfidenceRule(0.0, reads="drawn"), 1),
                                         (ConfidenceRule(1.01, reads="drawn"), 8),
                                         (ConfidenceRule(1.01, stop_when="uncertain", reads="drawn"), 1),
                                         (RefinementRule(0.0), 8), (RefinementRule(math.inf), 2)])
def test_rules_at_their_extremes_are_fixed_prefixes(tok, rule, k, greedy):
    """Same seed, same ids as the fixed prefix (the rule draws no id it does not keep)."""
    p = policy(tok)
    adaptive = decide(AdaptiveActor(p, rule, tok, num_exec=4), greedy)
    fixed = decide(p.with_prefix(k), greedy)
    ids = adaptive[keys.ACTION_TOKENS_KEY]
    assert ids.shape == (6, 8) and (adaptive[DEPTH_KEY] == k).all()
    assert torch.equal(ids[:, :k], fixed[keys.ACTION_TOKENS_KEY]) and (ids[:, k:] == PAD).all()
    torch.testing.assert_close(adaptive[LOG_PROB_KEY], fixed[LOG_PROB_KEY])


def test_confidence_rule_stops_rows_where_the_next_id_is_concentrated(tok):
    p = policy(tok, top_k=0)
    td = obs()

    def between(p_max):  # a threshold with rows on both sides
        middle = p_max.sort().values[2:4]
        assert middle[0] < middle[1]
        return float(middle.mean())

    with torch.no_grad():
        logits = p.teacher_forced(td, torch.zeros(6, 1, dtype=torch.long))  # the first id's distribution, [6, 1, V]
    top = logits.softmax(-1).max(-1).values[:, 0]  # [6]
    # reads="next": with the row's own first id, the second id's distribution decides
    out = decide(p.with_prefix(1), greedy=True)
    with torch.no_grad():
        second = p.teacher_forced(td, out[keys.ACTION_TOKENS_KEY].repeat(1, 2))[:, 1].softmax(-1).max(-1).values
    tau = between(second)
    out = decide(AdaptiveActor(p, ConfidenceRule(tau, lengths=(1, 8))), greedy=True)
    assert torch.equal(out[DEPTH_KEY], torch.where(second >= tau, 1, 8))
    inverse = decide(AdaptiveActor(p, ConfidenceRule(tau, stop_when="uncertain", lengths=(1, 8))), greedy=True)
    assert torch.equal(inverse[DEPTH_KEY], torch.where(second >= tau, 8, 1))
    # reads="drawn": the distribution the first id was drawn from decides
    tau = between(top)
    drawn = decide(AdaptiveActor(p, ConfidenceRule(tau, reads="drawn", lengths=(1, 8))), greedy=True)
    assert torch.equal(drawn[DEPTH_KEY], torch.where(top >= tau, 1, 8))


@pytest.mark.parametrize(("rule", "passes"), [(ConfidenceRule(0.0), 2), (ConfidenceRule(0.0, reads="drawn"), 1),
                                              (RefinementRule(math.inf), 2)])
def test_a_rule_reading_the_drawn_ids_spends_no_pass_past_its_stop(tok, rule, passes):
    """Stopping at i ids costs i forward passes (block size 1) when the rule reads what was drawn, i + 1 when
    it reads the next id's distribution."""
    p = policy(tok)
    calls = []
    step = p.blocks[0].step
    p.blocks[0].step = lambda *a, **kw: calls.append(1) or step(*a, **kw)
    depth = decide(AdaptiveActor(p, rule, tok, num_exec=4), greedy=True)[DEPTH_KEY]
    assert (depth == (2 if isinstance(rule, RefinementRule) else 1)).all() and len(calls) == passes


def test_recorded_depth_matches_the_ids_and_the_log_prob_is_get_dists(tok):
    p = policy(tok)
    for rule in (ConfidenceRule(0.05), RefinementRule(0.02)):
        out = decide(AdaptiveActor(p, rule, tok, num_exec=4), greedy=False)
        ids, depth = out[keys.ACTION_TOKENS_KEY], out[DEPTH_KEY]
        assert torch.equal(depth, (ids != PAD).sum(-1)) and set(depth.tolist()) <= {1, 2, 4, 8}
        pad = ids == PAD
        assert not (pad[:, :-1] & ~pad[:, 1:]).any(), "PAD only as a suffix"
        torch.testing.assert_close(p.get_dist(out).log_prob(ids).sum(-1), out[LOG_PROB_KEY])


def test_ragged_ids_decode_each_row_at_its_own_prefix(tok):
    ids = torch.randint(0, tok.vocab_size, (4, 8))
    ragged = ids.clone()
    for row, k in enumerate((2, 1, 4, 8)):
        ragged[row, k:] = PAD
    chunks = tok.decode(ragged)
    for row, k in enumerate((2, 1, 4, 8)):
        torch.testing.assert_close(chunks[row], tok.decode(ids[row : row + 1, :k])[0])
    with pytest.raises(ValueError, match="suffix"):
        tok.decode(torch.tensor([[3, PAD, 4, 5, 6, 7, 8, 9]]))
    with pytest.raises(ValueError, match="at least one id"):
        tok.decode(torch.full((1, 8), PAD))
    bins = BinTokenizer(ActionNormalizer(-torch.ones(D), torch.ones(D)), horizon=2)
    with pytest.raises(ValueError, match=r"\[0, 256\)"):
        bins.decode(torch.cat([torch.zeros(1, 7, dtype=torch.long), torch.full((1, 1), PAD)], 1))


def test_bad_rules_and_agents_raise(tok):
    with pytest.raises(ValueError, match="measure"):
        ConfidenceRule(0.5, measure="variance")
    with pytest.raises(ValueError, match="stop_when"):
        ConfidenceRule(0.5, stop_when="bored")
    with pytest.raises(ValueError, match="reads must be one of next, drawn"):
        ConfidenceRule(0.5, reads="last")
    with pytest.raises(ValueError, match="multiples of the block size"):
        AdaptiveActor(policy(tok, block_size=2), ConfidenceRule(0.5))
    with pytest.raises(ValueError, match="tokenizer and num_exec"):
        AdaptiveActor(policy(tok), RefinementRule(0.1))
    norm = ActionNormalizer(-torch.ones(2), torch.ones(2))
    fast = build_tokenizer("fast", norm, 8).fit(torch.cumsum(torch.randn(64, 8, 2) * 0.1, 1).clamp(-1, 1))
    fast_policy = TokenPolicy(obs_dim=O, num_tasks=T, vocab_size=fast.vocab_size, num_tokens=fast.num_tokens,
                              variable_length=True, width=16, depth=1)
    with pytest.raises(ValueError, match="variable-length"):
        AdaptiveActor(fast_policy, ConfidenceRule(0.5))
    bins = BinTokenizer(norm, horizon=4)
    bin_policy = TokenPolicy(obs_dim=O, num_tasks=T, vocab_size=bins.vocab_size, num_tokens=bins.num_tokens,
                             width=16, depth=1)
    with pytest.raises(ValueError, match="prefix-decodable"):
        AdaptiveActor(bin_policy, ConfidenceRule(0.5), bins, num_exec=2)
    agent = TokenAgent(tok, policy(tok), suite="metaworld", tasks=["coffee-pull", "box-close"], num_exec=4)
    with pytest.raises(ValueError, match="not both"):
        agent.actor(2, depth=ConfidenceRule(0.5))
    chunk = ChunkAgent(ChunkPolicy(obs_dim=O, num_tasks=T, horizon=H, action_dim=D, width=16), suite="metaworld",
                       tasks=["coffee-pull", "box-close"], num_exec=4)
    with pytest.raises(ValueError, match="no adaptive depth"):
        chunk.actor(depth=ConfidenceRule(0.5))


def test_evaluation_records_the_ids_each_decision_used(tok):
    p = TokenPolicy(obs_dim=39, num_tasks=2, vocab_size=tok.vocab_size, num_tokens=8, width=32, depth=1).eval()
    agent = TokenAgent(tok, p, suite="metaworld", tasks=["coffee-pull", "box-close"], num_exec=4)
    kwargs = {"episodes_per_task": 2, "num_envs": 2, "max_steps": 24, "parallel": False, "progress": False}
    adaptive = evaluate_agent(agent, depth=ConfidenceRule(0.03), **kwargs)
    counts = adaptive["tokens_by_task"]
    assert sum(sum(c.values()) for c in counts.values()) == adaptive["decisions"] == 4 * 6
    assert set().union(*counts.values()) <= {"1", "2", "4", "8"} and 1 <= adaptive["mean_tokens"] <= 8
    assert [len(v) for v in adaptive["tokens_by_decision"].values()] == [6, 6]
    fixed = evaluate_agent(agent, prefix=2, **kwargs)
    assert fixed["mean_tokens"] == 2 and fixed["tokens_by_task"] == {t: {"2": 12} for t in agent.tasks}
    one = obs(1).set(keys.OBS_HISTORY, torch.zeros(1, 2, 39)).set(keys.TASK, torch.eye(2)[:1])
    assert decision_latency(agent, one, depth=RefinementRule(0.1), repeats=2) > 0
    by_depth = latency_by_depth({"k4": (agent, 4), "second": (agent, RefinementRule(math.inf))}, obs(2).set(
        keys.OBS_HISTORY, torch.zeros(2, 2, 39)).set(keys.TASK, torch.eye(2)), rounds=1, repeats=2)
    assert list(by_depth["k4"]) == [4] and list(by_depth["second"]) == [2], "each decision timed by its ids"
