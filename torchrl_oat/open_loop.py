"""Open-loop action error: how far an agent's chunks lie from the demonstrator's on held-out demo windows.

Closed-loop success needs the simulator (minutes per prefix length); the open-loop error needs only the
validation windows (seconds). For every window the agent decides from the demo's own observation history as
it would in an env (the given prefix, sampling under TorchRL's exploration type), and its chunk is compared
with the chunk the expert executed next. For a :class:`~torchrl_oat.agent.TokenAgent` the error splits into
what the code loses (the tokenizer's reconstruction of the demo chunk from its own first ``k`` ids: the floor
any policy of these ids meets) and what the policy's choice of ids adds, and the ids are compared position by
position with the demo's. :func:`position_costs` prices each position alone: the error one wrong id there adds
to the demo ids' own decoding; :func:`first_id_attribution` asks how much of the agent's error its first id
accounts for.

All errors are mean squared errors in normalised action units (each dimension's train range mapped to
[-1, 1]), over the first ``num_exec`` steps (``executed_*``: what the env runs) or the whole chunk.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_oat import keys
    >>> from torchrl_oat.agent import TokenAgent
    >>> from torchrl_oat.normalize import ActionNormalizer
    >>> from torchrl_oat.policy import TokenPolicy
    >>> from torchrl_oat.tokenizers import BinTokenizer
    >>> tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=32)
    >>> policy = TokenPolicy(obs_dim=39, num_tasks=1, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens,
    ...                      width=16, depth=1)
    >>> agent = TokenAgent(tok, policy, suite="metaworld", tasks=["coffee-pull-v3"], num_exec=8)
    >>> windows = TensorDict({keys.OBS_HISTORY: torch.randn(5, 2, 39), keys.TASK: torch.ones(5, 1),
    ...                       keys.ACTION_CHUNK_KEY: torch.rand(5, 32, 4) * 2 - 1}, [5])
    >>> err = open_loop_error(agent, windows, normalizer=tok.normalizer)
    >>> err["windows"], len(err["id_agreement"]), err["code_executed_mse"] < 1e-4
    (5, 128, True)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_oat import keys
from torchrl_oat.device import module_device
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.transforms import OATTokenize


def open_loop_error(agent, windows: TensorDictBase, *, normalizer: ActionNormalizer, prefix: int | None = None,
                    exploration: ExplorationType = ExplorationType.RANDOM, greedy_after: int | None = None,
                    seed: int = 0, batch: int = 1024) -> dict:
    """The agent's open-loop error on demo ``windows``.

    Args:
        agent: a :class:`~torchrl_oat.agent.TokenAgent` or :class:`~torchrl_oat.agent.ChunkAgent`.
        windows: demo windows ``[N]`` with ``observation_history [N, To, O]``, ``task [N, T]`` and the expert's
            chunk ``("vla_action", "chunk") [N, H, D]`` (e.g. ``DemoWindows.val``).
        normalizer: the units errors are measured in (fit it on the train actions, the same for every agent
            compared).
        prefix: ``k``, the ids a decision uses (``None``: all ``K``; must be ``None`` for a ``ChunkAgent``).
        exploration: ``RANDOM`` samples as evaluation does; ``DETERMINISTIC`` takes the argmax.
        greedy_after: ``RANDOM`` draws only the first so many ids, the later ones are the argmax (``None``: all).
        seed: seeds the sampling (the global RNG is restored afterwards).
        batch: windows decided together.

    Returns:
        ``executed_mse`` / ``chunk_mse``: the agent's chunk against the expert's; for a token agent also
        ``code_executed_mse`` / ``code_chunk_mse`` (the demo chunk through the tokenizer at ``k``),
        ``choice_executed_mse`` (the agent's chunk against that reconstruction: the policy's share),
        ``id_agreement [k]`` (share of windows whose i-th id is the demo's) and ``prefix_agreement [k]``
        (share whose first i + 1 ids all are); and ``windows``.
    """
    agent.check_prefix(prefix)
    _check_windows(windows, "open_loop_error")
    actor, device, steps = agent.actor(prefix, greedy_after=greedy_after), module_device(agent.policy), agent.num_exec
    tok = agent.tokenizer
    tokenize = OATTokenize(tok) if tok is not None else None
    sums: dict[str, torch.Tensor] = {}

    def add(name: str, value: torch.Tensor) -> None:
        sums[name] = sums.get(name, 0) + value.double().sum(0)

    with torch.random.fork_rng(devices=[]), set_exploration_type(exploration), torch.inference_mode():
        torch.manual_seed(seed)
        for part in windows.split(batch):
            target = normalizer.normalize(part.get(keys.ACTION_CHUNK_KEY))  # [b, H, D]
            decision = actor(part.select(keys.OBS_HISTORY, keys.TASK).to(device))
            chunk = normalizer.normalize(agent.chunk(decision).float().cpu())
            err = (chunk - target) ** 2  # [b, H, D]
            add("executed_mse", err[:, :steps].mean((1, 2)))
            add("chunk_mse", err.mean((1, 2)))
            if tok is None:
                continue
            ids = decision.get(keys.ACTION_TOKENS_KEY).cpu()  # [b, k]
            demo_ids = tokenize(part.select(keys.ACTION_CHUNK_KEY).to(module_device(tok))).get(
                keys.ACTION_TOKENS_KEY).cpu()[:, : ids.shape[-1]]
            code = normalizer.normalize(tok.decode(demo_ids.to(module_device(tok))).float().cpu())
            add("code_executed_mse", ((code - target) ** 2)[:, :steps].mean((1, 2)))
            add("code_chunk_mse", ((code - target) ** 2).mean((1, 2)))
            add("choice_executed_mse", ((chunk - code) ** 2)[:, :steps].mean((1, 2)))
            same = ids == demo_ids  # [b, k]
            add("id_agreement", same)
            add("prefix_agreement", same.cumprod(-1))
    n = windows.shape[0]
    out = {name: (total / n).tolist() for name, total in sums.items()}
    return {**out, "windows": n}


def _check_windows(windows: TensorDictBase, what: str) -> None:
    if windows.shape[0] == 0:
        raise ValueError(f"{what} needs at least one window")
    missing = [k for k in (keys.OBS_HISTORY, keys.TASK, keys.ACTION_CHUNK_KEY) if k not in windows.keys(True)]
    if missing:
        raise ValueError(f"the windows lack {missing}")


def position_costs(agent, windows: TensorDictBase, *, normalizer: ActionNormalizer, seed: int = 0,
                   batch: int = 1024) -> dict:
    """What one wrong id costs at each position of a token agent's fixed-length ids, on demo ``windows``.

    Each window's demo chunk is encoded; the id at one position ``p`` is replaced by the policy's draw there
    (teacher-forced on the demo's ids before ``p``, with sampling's temperature and top-k), and the sequence is
    decoded and compared with the demo ids' own decoding: the error the policy's mistake at ``p`` alone adds.

    Returns:
        per position ``[K]``: ``agreement`` (share of windows where the draw is the demo's id), ``executed_cost``
        and ``tail_cost`` (the error on the first ``num_exec`` steps and on the rest, mean over the windows where
        the draw differs; 0 where it never does), ``cost`` (the executed error over all windows); and ``windows``.
    """
    _check_windows(windows, "position_costs")
    tok, policy, steps = agent.tokenizer, agent.policy, agent.num_exec
    if tok is None or tok.variable_length:
        raise ValueError("position_costs needs a token agent with fixed-length ids")
    device, tok_device = module_device(policy), module_device(tok)
    generator = torch.Generator().manual_seed(seed)
    sums = {name: torch.zeros(tok.num_tokens, dtype=torch.float64) for name in ("executed", "tail", "wrong")}
    with torch.inference_mode():
        for part in windows.split(batch):
            demo_ids = tok.encode(part.get(keys.ACTION_CHUNK_KEY).to(tok_device)).cpu()  # [b, K]
            floor = normalizer.normalize(tok.decode(demo_ids.to(tok_device)).float().cpu())  # [b, H, D]
            probs = policy.logits(part.select(keys.OBS_HISTORY, keys.TASK).to(device),
                                  demo_ids.to(device)).float().softmax(-1).cpu()  # [b, K, V]
            for p in range(tok.num_tokens):
                ids = demo_ids.clone()
                ids[:, p] = torch.multinomial(probs[:, p], 1, generator=generator)[:, 0]
                wrong = ids[:, p] != demo_ids[:, p]
                err = (normalizer.normalize(tok.decode(ids.to(tok_device)).float().cpu()) - floor) ** 2
                sums["wrong"][p] += wrong.sum()
                sums["executed"][p] += err[:, :steps].mean((1, 2))[wrong].double().sum()
                sums["tail"][p] += err[:, steps:].mean((1, 2))[wrong].double().sum() if steps < err.shape[1] else 0.0
    n, wrong = windows.shape[0], sums["wrong"].clamp_min(1)
    return {"agreement": (1.0 - sums["wrong"] / n).tolist(), "executed_cost": (sums["executed"] / wrong).tolist(),
            "tail_cost": (sums["tail"] / wrong).tolist(), "cost": (sums["executed"] / n).tolist(), "windows": n}


def first_id_attribution(agent, windows: TensorDictBase, *, normalizer: ActionNormalizer, seed: int = 0,
                         batch: int = 1024) -> dict:
    """How much of a token agent's open-loop error its first id accounts for, on demo ``windows``.

    The agent decides every window at its full length, sampling as evaluation does. Each decision is decoded
    three ways and compared with the expert's executed actions: the agent's own ids; the demo's ids with only
    the first replaced by the agent's (what a wrong first id costs alone); and the agent's ids with the demo's
    first id (what the later ids cost once the first is right). If the first id were the bottleneck, the third
    error would be small; if the later ids follow a wrong first one, it stays near the agent's own.

    Returns:
        ``first_agreement`` (share of windows whose first id is the demo's); ``executed_mse`` (the agent's ids),
        ``first_only_mse`` and ``demo_first_mse`` (the two swaps), ``executed_mse_first_right`` /
        ``executed_mse_first_wrong`` (the agent's error on each side of the split; NaN where a side is empty),
        ``median_executed_mse`` (the typical window); and ``windows``. All over the first ``num_exec`` steps.
    """
    _check_windows(windows, "first_id_attribution")
    tok, steps = agent.tokenizer, agent.num_exec
    if tok is None or tok.variable_length:
        raise ValueError("first_id_attribution needs a token agent with fixed-length ids")
    actor, device, tok_device = agent.actor(), module_device(agent.policy), module_device(tok)
    parts = {name: [] for name in ("agent", "first_only", "demo_first", "right")}

    def executed(ids: torch.Tensor, target: torch.Tensor) -> torch.Tensor:  # [b, K] -> [b]
        chunk = normalizer.normalize(tok.decode(ids.to(tok_device)).float().cpu())
        return ((chunk - target) ** 2)[:, :steps].mean((1, 2))

    with torch.random.fork_rng(devices=[]), set_exploration_type(ExplorationType.RANDOM), torch.inference_mode():
        torch.manual_seed(seed)
        for part in windows.split(batch):
            target = normalizer.normalize(part.get(keys.ACTION_CHUNK_KEY))  # [b, H, D]
            ids = actor(part.select(keys.OBS_HISTORY, keys.TASK).to(device)).get(keys.ACTION_TOKENS_KEY).cpu()
            demo = tok.encode(part.get(keys.ACTION_CHUNK_KEY).to(tok_device)).cpu()  # [b, K]
            first_only, demo_first = demo.clone(), ids.clone()
            first_only[:, 0], demo_first[:, 0] = ids[:, 0], demo[:, 0]
            parts["agent"].append(executed(ids, target))
            parts["first_only"].append(executed(first_only, target))
            parts["demo_first"].append(executed(demo_first, target))
            parts["right"].append(ids[:, 0] == demo[:, 0])
    err, right = torch.cat(parts["agent"]).double(), torch.cat(parts["right"])
    return {"first_agreement": float(right.double().mean()), "executed_mse": float(err.mean()),
            "first_only_mse": float(torch.cat(parts["first_only"]).double().mean()),
            "demo_first_mse": float(torch.cat(parts["demo_first"]).double().mean()),
            "executed_mse_first_right": float(err[right].mean()), "executed_mse_first_wrong": float(err[~right].mean()),
            "median_executed_mse": float(err.median()), "windows": windows.shape[0]}


__all__ = ["first_id_attribution", "open_loop_error", "position_costs"]
