"""Decision latency at batch 1: OAT with k = 1, 2, 4, 8 tokens versus Bin, on the same policy backbone.

    python recipes/benchmark_latency.py                       # untrained models of the default sizes
    python recipes/benchmark_latency.py --run runs/metaworld-mt4-oat-seed0 --bin-run runs/metaworld-mt4-bin-seed0

A decision is: encode the observation, sample k ids with the KV cache, decode the chunk. Latency does not
depend on the weights' values, so by default the models are freshly built with the default sizes; ``--run``
/ ``--bin-run`` measure a bc_oat run's own policy and tokenizer instead. The measurements are interleaved
(round-robin over the configurations, ``--rounds`` times) so that the machine's load drifts affect every
configuration alike; the medians and the Bin / OAT8 ratio are printed and written as JSON.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from tensordict import TensorDict

from torchrl_oat import keys, report
from torchrl_oat.evaluation import latency_by_prefix
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.tokenizers import load_tokenizer
from torchrl_oat.tokenizers.factory import build_tokenizer


@dataclass
class Args:
    run: str | None = None
    """A bc_oat run directory with an OAT tokenizer.pt and policy.pt (default: fresh default-size models)."""
    bin_run: str | None = None
    """A bc_oat run directory with a Bin tokenizer and policy (default: fresh default-size models)."""
    obs_dim: int = 39
    """O of the fresh models (MetaWorld's 39)."""
    num_tasks: int = 4
    """T of the fresh models."""
    action_dim: int = 4
    """D of the fresh models."""
    rounds: int = 10
    """Round-robin rounds; each measures every configuration ``repeats`` times."""
    repeats: int = 20
    """Decisions per configuration per round."""
    threads: int = 1
    """torch threads (batch-1 decisions are op-overhead bound: 1 is fastest here)."""
    out: str = "runs/latency.json"
    """Where the JSON goes."""


def load_or_build(run: str | None, kind: str, args: Args):
    if run is not None:
        return TokenPolicy.load(Path(run) / "policy.pt"), load_tokenizer(Path(run) / "tokenizer.pt")
    norm = ActionNormalizer(-torch.ones(args.action_dim), torch.ones(args.action_dim))
    tok = build_tokenizer(kind, norm, 32).eval()
    policy = TokenPolicy(obs_dim=args.obs_dim, num_tasks=args.num_tasks, vocab_size=tok.vocab_size,
                         num_tokens=tok.num_tokens).eval()  # TokenPolicyConfig's defaults
    return policy, tok


def main(args: Args) -> dict:
    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    oat, oat_tok = load_or_build(args.run, "oat", args)
    bin_policy, bin_tok = load_or_build(args.bin_run, "bin", args)
    obs = TensorDict({keys.OBS_HISTORY: torch.randn(1, oat.obs_horizon, oat.config["obs_dim"]),
                      keys.TASK: torch.eye(oat.config["num_tasks"])[:1]}, [1])
    configs = {f"oat{k}": (oat, oat_tok, k) for k in (1, 2, 4, 8)} | {"bin": (bin_policy, bin_tok, None)}
    median = latency_by_prefix(configs, obs, rounds=args.rounds, repeats=args.repeats)
    results = {"latency_ms": median, "bin_over_oat8": median["bin"] / median["oat8"],
               "tokens": {"oat": oat_tok.num_tokens, "bin": bin_tok.num_tokens}, "threads": args.threads,
               "backbone": {k: oat.config[k] for k in ("width", "depth", "heads")}}
    for name, ms in median.items():
        print(f"{name:>5}: {ms:7.2f} ms")
    print(f"Bin / OAT8 latency ratio: {results['bin_over_oat8']:.1f}")
    report.write_json(args.out, results)
    return results


if __name__ == "__main__":
    main(tyro.cli(Args))
