"""Batch-1 decision latency: the wall time of one decision (sample the ids, decode the chunk) per configuration.

A decision is timed end to end on the policy's device: the agent's actor writes its ids (or a raw chunk) and
:meth:`~torchrl_oat.agent.Agent.chunk` decodes them. Configurations are measured round-robin so that load
drifts on a shared machine affect them alike.
"""

from __future__ import annotations

import time

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_oat.depth import DepthRule
from torchrl_oat.device import module_device, synchronize


def decision_latency(agent, observation: TensorDict, *, prefix: int | None = None, depth=None, repeats: int = 50,
                     warmup: int = 5) -> float:
    """Median wall time (ms) of one decision at the batch of ``observation``: the agent's actor writes its
    decision (``k`` ids, or a raw chunk) and :meth:`~torchrl_oat.agent.Agent.chunk` turns it into the chunk,
    on the policy's device (ids move to the tokenizer's). ``depth``: an adaptive-depth rule instead of ``k``
    (its latency depends on the observation: time each one of a set, :func:`mean_decision_latency`).

    Examples:
        >>> import torch
        >>> from torchrl_oat.agent import TokenAgent
        >>> from torchrl_oat.normalize import ActionNormalizer
        >>> from torchrl_oat.policy import TokenPolicy
        >>> from torchrl_oat.tokenizers import BinTokenizer
        >>> tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=2)
        >>> policy = TokenPolicy(obs_dim=39, num_tasks=1, vocab_size=tok.vocab_size, num_tokens=8, width=16, depth=1)
        >>> agent = TokenAgent(tok, policy, suite="metaworld", tasks=["coffee-pull"], num_exec=2)
        >>> obs = TensorDict({"observation_history": torch.zeros(1, 2, 39), "task": torch.ones(1, 1)}, [1])
        >>> decision_latency(agent, obs, repeats=3) > 0
        True
    """
    times = []
    actor = agent.actor(prefix, depth)
    device = module_device(agent.policy)
    observation = observation.to(device)
    with set_exploration_type(ExplorationType.RANDOM), torch.inference_mode():
        for i in range(warmup + repeats):
            td = observation.clone()
            tick = time.perf_counter()
            agent.chunk(actor(td))
            synchronize(device)
            if i >= warmup:
                times.append(time.perf_counter() - tick)
    return 1000.0 * float(torch.tensor(times).median())


def latency_by_prefix(configs: dict, observation: TensorDict, *, rounds: int = 5, repeats: int = 20,
                      warmup: int = 2) -> dict[str, float]:
    """Median decision latency (ms) at the batch of ``observation`` of several ``name: (agent, k_or_rule)``
    configurations (a fixed prefix ``k``, or a :class:`~torchrl_oat.depth.DepthRule`), measured round-robin
    (``rounds`` times ``repeats`` decisions each) so that load drifts on a shared machine affect them alike;
    the median is taken over the rounds' medians."""
    samples = {name: [] for name in configs}
    for _ in range(rounds):
        for name, (agent, how) in configs.items():
            rule = how if isinstance(how, DepthRule) else None
            samples[name].append(decision_latency(agent, observation, prefix=None if rule else how, depth=rule,
                                                  repeats=repeats, warmup=warmup))
    return {name: float(torch.tensor(v).median()) for name, v in samples.items()}


def mean_decision_latency(configs: dict, observations: TensorDict, *, rounds: int = 3,
                          repeats: int = 5) -> dict[str, float]:
    """Mean over the rows of ``observations [N]`` of each row's batch-1 :func:`latency_by_prefix` (ms): what an
    adaptive rule costs, whose depth depends on the observation."""
    rows = [latency_by_prefix(configs, observations[r : r + 1], rounds=rounds, repeats=repeats, warmup=1)
            for r in range(observations.shape[0])]
    return {name: sum(row[name] for row in rows) / len(rows) for name in configs}
