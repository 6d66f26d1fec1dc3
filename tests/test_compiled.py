"""Compiled decisions: the same ids and chunks as eager for the same generator state, a clean eager fallback,
the configurations that cannot compile refused by name, and inverse-CDF draws that follow the distribution."""

import pytest
import torch
from tensordict import TensorDict
from torch._dynamo.utils import counters
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_oat import keys
from torchrl_oat.agent import TokenAgent
from torchrl_oat.compiled import Compiled
from torchrl_oat.depth import ConfidenceRule
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.tokenizers import OATTokenizer
from torchrl_oat.tokenizers.factory import build_tokenizer
from torchrl_oat.top_k import TopKSampling
from torchrl_oat.transformer import step_attention, step_linear

O, T = 6, 2


def observations(batch=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({keys.OBS_HISTORY: torch.randn(batch, 2, O, generator=g),
                       keys.TASK: torch.eye(T)[torch.arange(batch) % T]}, [batch])


def tiny_agent(block_size=1, **policy_fields):
    torch.manual_seed(0)
    tok = OATTokenizer(ActionNormalizer(-torch.ones(2), torch.ones(2)), horizon=8, num_tokens=4, width=16, heads=2,
                       encoder_depth=1, decoder_depth=1).eval()
    with torch.no_grad():  # leave the zero-initialised decoder head: an untrained tokenizer would decode zeros
        for p in tok.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    policy = TokenPolicy(obs_dim=O, num_tasks=T, vocab_size=tok.vocab_size, num_tokens=4, width=16, depth=1,
                         heads=2, block_size=block_size, **policy_fields).eval()
    return TokenAgent(tok, policy, suite="metaworld", tasks=["coffee-pull", "box-close"], num_exec=4)


def test_the_compiled_decision_gives_eager_ids_and_chunks():
    """Block-wise (b = 2) with coarse-to-fine decoding: drawn ids, argmax ids and a block across the boundary."""
    agent = tiny_agent(block_size=2)
    breaks = sum(counters["graph_break"].values())
    with set_exploration_type(ExplorationType.RANDOM), torch.inference_mode():
        for seed in (1, 2):
            torch.manual_seed(seed)
            eager = agent.actor(4, greedy_after=1)(observations(seed=seed))
            torch.manual_seed(seed)
            compiled = agent.actor(4, greedy_after=1, compiled=True)(observations(seed=seed))
            assert torch.equal(eager[keys.ACTION_TOKENS_KEY], compiled[keys.ACTION_TOKENS_KEY])
            torch.testing.assert_close(eager["action_log_prob"], compiled["action_log_prob"], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(agent.chunk(eager), agent.chunk(compiled, compiled=True), atol=1e-5, rtol=1e-5)
    # it compiled rather than fell back (the failure is kept on the class's descriptor)
    failures = TokenPolicy.compiled_decision.failure, OATTokenizer.compiled_decode.failure
    assert failures == (None, None), f"compiling failed here (a C++ compiler is needed): {failures}"
    # each is one program: no eager piece in between (the decoder's constant first half is handed in)
    assert sum(counters["graph_break"].values()) == breaks, dict(counters["graph_break"])


def test_the_compiled_decoding_sees_a_changed_weight():
    """The decoder's constant first half is computed eagerly and handed in, so an update (an RL step) is seen."""
    tok = tiny_agent().tokenizer
    ids = torch.randint(0, tok.vocab_size, (3, 4), generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        before = tok.decode(ids, compiled=True)
    with torch.no_grad():
        tok.decoder.blocks[0].attn.qkv.weight.mul_(1.5)  # in place, as an optimiser step
    with torch.inference_mode():
        after = tok.decode(ids, compiled=True)
        torch.testing.assert_close(after, tok.decode(ids), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(after, before, atol=1e-4)


def test_a_failing_compiler_falls_back_to_eager_with_a_warning():
    calls = []

    def double(owner, x):
        calls.append(x)
        return 2 * x

    def broken(owner, x):
        raise RuntimeError("no C++ compiler")

    fn = Compiled(double, "doubling", enabled=False)
    fn.compiled = broken  # as if torch.compile's program could not be built
    with pytest.warns(RuntimeWarning, match="compiling doubling failed .*no C\\+\\+ compiler.*eagerly"):
        assert fn(None, torch.ones(1)).item() == 2.0
    assert isinstance(fn.failure, RuntimeError)
    assert fn(None, torch.ones(1)).item() == 2.0 and len(calls) == 2  # eager from then on, no second warning


def test_a_compiled_method_keeps_a_program_per_shape_past_dynamos_default_limit(monkeypatch):
    compile_ = torch.compile  # dynamo's eager backend: the same caching, no C++ to build
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: compile_(fn, **{**kw, "backend": "eager", "options": None}))

    class Scale(torch.nn.Module):
        def scale(self, x):
            return 3 * x

        fast = Compiled(scale, "scaling")

    graphs = counters["stats"]["unique_graphs"]
    for n in range(1, 13):  # 12 shapes: past dynamo's default of 8, which would run the last four eagerly
        assert Scale().fast(torch.ones(n)).sum().item() == 3 * n
    assert counters["stats"]["unique_graphs"] - graphs == 12


def test_bad_input_to_a_compiled_decision_raises_the_eager_error():
    policy = tiny_agent().policy
    bad = TensorDict({keys.OBS_HISTORY: torch.randn(1, 3, O), keys.TASK: torch.eye(T)[:1]}, [1])
    with pytest.raises(ValueError, match="observation_history must be"):
        policy.sample(bad, compiled=True)


def test_configurations_that_cannot_compile_are_refused_by_name():
    agent = tiny_agent()
    with pytest.raises(ValueError, match="not a depth rule"):
        agent.actor(depth=ConfidenceRule(0.5), compiled=True)
    with pytest.raises(ValueError, match="not with a stop head"):
        tiny_agent(stop_lengths=(2,)).policy.with_prefix(None, compiled=True)
    with pytest.raises(ValueError, match="not with use_cache=False"):
        agent.policy.sample(observations(), use_cache=False, compiled=True)
    fast = build_tokenizer("fast", ActionNormalizer(-torch.ones(2), torch.ones(2)), 8)
    fast.fit(torch.cumsum(torch.randn(64, 8, 2) * 0.1, 1).clamp(-1, 1))
    policy = TokenPolicy(obs_dim=O, num_tasks=T, vocab_size=fast.vocab_size, num_tokens=fast.num_tokens,
                         variable_length=True, width=16, depth=1)
    with pytest.raises(ValueError, match="not with variable-length ids"):
        policy.with_prefix(None, compiled=True)


def test_inverse_cdf_draws_follow_the_distribution():
    probs = torch.tensor([0.5, 0.3, 0.15, 0.05])
    logp = probs.log().expand(40000, 4)
    ids, picked = TopKSampling.pick(logp, None, False, torch.rand(40000, generator=torch.Generator().manual_seed(0)))
    freq = torch.bincount(ids, minlength=4) / 40000.0
    assert (freq - probs).abs().max() < 0.01  # 4 s.e. of the largest share is 0.01
    torch.testing.assert_close(picked, probs.log()[ids])
    # a uniform at or above the last cumulative sum (rounding) still picks a real id
    assert TopKSampling.pick(logp[:1], None, False, torch.tensor([0.9999999]))[0].item() == 3


def test_step_ops_outside_a_compiled_program_are_the_plain_ops():
    x, w, b = torch.randn(3, 1, 8), torch.randn(5, 8), torch.randn(5)
    assert torch.equal(step_linear(x, w, b), torch.nn.functional.linear(x, w, b))
    q, k, v = torch.randn(1, 2, 2, 4), torch.randn(1, 2, 5, 4), torch.randn(1, 2, 5, 4)
    assert torch.equal(step_attention(q, k, v), torch.nn.functional.scaled_dot_product_attention(q, k, v))
