"""Decision latency: OAT with k = 1, 2, 4, 8 tokens, block-wise decoding (BAR, b = 2, 4, 8) for OAT8 and
FASTER8, and Bin, on the same policy backbone, at batch 1 and 8.

    python recipes/benchmark_latency.py                       # untrained models of the default sizes
    python recipes/benchmark_latency.py --run runs/metaworld-mt4-oat-seed0 --bin-run runs/metaworld-mt4-bin-seed0

A decision is: encode the observation, sample k ids with the KV cache (b ids per forward pass under BAR), decode
the chunk; eagerly, and for OAT8 at ``--compiled`` block sizes also as compiled programs
(``agent.actor(compiled=True)`` and the tokenizer's compiled decoding; compiled before the timed rounds, the
seconds it took are printed and written). Latency does not depend on the weights' values, so by default the models
are freshly built with the default sizes; ``--run`` / ``--bin-run`` measure a bc_oat run's own policy and
tokenizer instead (BAR configurations are then fresh policies of the same sizes). The measurements are interleaved
(round-robin over the configurations, ``--rounds`` times) so that the machine's load drifts affect every
configuration alike; the medians, the Bin / OAT8, OAT8 / BAR and eager / compiled ratios are printed and written
as JSON.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
import tyro
from tensordict import TensorDict

from torchrl_oat import keys, report
from torchrl_oat.agent import TokenAgent, load_agent
from torchrl_oat.envs import resolve_tasks
from torchrl_oat.latency import decision_times, latency_by_prefix
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.tokenizers.factory import build_tokenizer
from torchrl_oat.tokenizers.faster import DIM_GROUPS


@dataclass
class Args:
    run: str | None = None
    """A bc_oat OAT run (its agent.pt, or the file itself; default: fresh default-size models)."""
    bin_run: str | None = None
    """A bc_oat Bin run (its agent.pt; default: fresh default-size models)."""
    rounds: int = 10
    """Round-robin rounds; each measures every configuration ``repeats`` times."""
    repeats: int = 20
    """Decisions per configuration per round."""
    threads: int = 1
    """torch threads (batch-1 decisions are op-overhead bound: 1 is fastest here)."""
    batches: tuple[int, ...] = (1, 8)
    """Observation batch sizes (1: one robot; 8: the evaluation's vectorised envs)."""
    blocks: tuple[int, ...] = (2, 4, 8)
    """BAR block sizes for OAT8 (and 4 for FASTER8, when it divides its K)."""
    compiled: tuple[int, ...] = (1, 4)
    """Block sizes at which OAT8 is also measured compiled (``agent.actor(compiled=True)``; each batch size and
    block size compiles once, up to two minutes on a 2-core CPU with an empty compiler cache); ``()``: none."""
    out: str = "runs/latency.json"
    """Where the JSON goes."""


def with_policy(tok, like: TokenAgent, block_size: int = 1) -> TokenAgent:
    """``tok`` with a fresh policy of TokenPolicyConfig's default sizes (``block_size`` ids per forward) for the
    observations and tasks of the agent ``like``."""
    policy = TokenPolicy(obs_dim=like.policy.config["obs_dim"], num_tasks=len(like.tasks), vocab_size=tok.vocab_size,
                         num_tokens=tok.num_tokens, block_size=block_size).eval()
    return TokenAgent(tok, policy, suite=like.suite, tasks=like.tasks, num_exec=like.num_exec)


def fresh(kind: str, **tokenizer_fields) -> TokenAgent:
    """A fresh tokenizer of ``kind`` and a fresh default-size policy for MetaWorld MT4."""
    tok = build_tokenizer(kind, ActionNormalizer(-torch.ones(4), torch.ones(4)), 32, **tokenizer_fields).eval()
    tasks = resolve_tasks("metaworld", "mt4")
    policy = TokenPolicy(obs_dim=39, num_tasks=len(tasks), vocab_size=tok.vocab_size, num_tokens=tok.num_tokens)
    return TokenAgent(tok, policy.eval(), suite="metaworld", tasks=tasks, num_exec=16)


def main(args: Args) -> dict:
    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    oat = load_agent(args.run) if args.run else fresh("oat")
    bins = load_agent(args.bin_run) if args.bin_run else fresh("bin")
    faster = with_policy(fresh("faster", dim_groups=DIM_GROUPS["metaworld"]).tokenizer, oat)
    K = faster.num_tokens
    configs = {f"oat{k}": (oat, k) for k in (1, 2, 4, 8)}
    configs |= {f"oat8-b{b}": (with_policy(oat.tokenizer, oat, b), None) for b in args.blocks}
    configs |= {f"faster{K}": (faster, None)}
    if 4 in args.blocks and K % 4 == 0:
        configs[f"faster{K}-b4"] = (with_policy(faster.tokenizer, oat, 4), None)
    configs["bin"] = (bins, None)
    for b in args.compiled:
        agent = oat if b == 1 else configs[f"oat8-b{b}"][0] if b in args.blocks else with_policy(oat.tokenizer, oat, b)
        configs["oat8-compiled" if b == 1 else f"oat8-b{b}-compiled"] = (agent, None, True)
    obs_horizon, obs_dim, num_tasks = oat.obs_horizon, oat.policy.config["obs_dim"], len(oat.tasks)
    results = {"latency_ms": {}, "tokens": {"oat": oat.num_tokens, "faster": K, "bin": bins.num_tokens},
               "threads": args.threads, "backbone": {k: oat.policy.config[k] for k in ("width", "depth", "heads")},
               "machine": report.machine()}
    for batch in args.batches:
        obs = TensorDict({keys.OBS_HISTORY: torch.randn(batch, obs_horizon, obs_dim),
                          keys.TASK: torch.eye(num_tasks)[torch.arange(batch) % num_tasks]}, [batch])
        compiling = {}
        for name, (agent, how, *compiled) in configs.items():  # compile outside the timed rounds
            if compiled:
                tick = time.perf_counter()
                decision_times(agent, obs, prefix=how, repeats=1, warmup=0, compiled=True)
                compiling[name] = round(time.perf_counter() - tick, 1)
        median = latency_by_prefix(configs, obs, rounds=args.rounds, repeats=args.repeats)
        results["latency_ms"][f"batch{batch}"] = median
        results.setdefault("compile_s", {})[f"batch{batch}"] = compiling
        print(f"batch {batch}:")
        for name, ms in median.items():
            print(f"  {name:>10}: {ms:7.2f} ms")
        print(f"  Bin / OAT8: {median['bin'] / median['oat8']:.1f}; OAT8 / BAR: "
              + ", ".join(f"b={b} {median['oat8'] / median[f'oat8-b{b}']:.2f}" for b in args.blocks))
        if compiling:
            print("  eager / compiled (same block size): "
                  + ", ".join(f"{name} {median[name.removesuffix('-compiled')] / median[name]:.2f}"
                              for name in compiling if name.removesuffix("-compiled") in median)
                  + "; compile s: " + ", ".join(f"{name} {s}" for name, s in compiling.items()))
    report.write_json(args.out, results)
    return results


if __name__ == "__main__":
    main(tyro.cli(Args))
