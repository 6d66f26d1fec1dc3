"""Batch-1 decision latency: the wall time of one decision (sample the ids, decode the chunk) per configuration.

A decision is timed end to end on the policy's device: the agent's actor writes its ids (or a raw chunk) and
:meth:`~torchrl_oat.agent.Agent.chunk` decodes them. Configurations are measured round-robin so that load
drifts on a shared machine affect them alike. A decision that may stop early (a depth rule, a stop head) is also
timed by the ids it used (:func:`latency_by_depth`), so that its mean latency can be weighted by the ids it
chose where it was evaluated.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch.utils.benchmark import Timer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_oat.depth import DepthRule
from torchrl_oat.device import module_device
from torchrl_oat.keys import ACTION_TOKENS_KEY, PAD


def decision_times(agent, observation: TensorDict, *, prefix: int | None = None, depth=None, repeats: int = 50,
                   warmup: int = 5, compiled: bool = False) -> tuple[list[float], list[int]]:
    """Wall times (ms) of ``repeats`` decisions at the batch of ``observation`` (after ``warmup`` untimed ones),
    and the ids the first row of each wrote (``k`` for a fixed prefix; the rule's or the stop head's choice
    where a decision may stop early; 0 for an agent that writes raw chunks). See :func:`decision_latency`."""
    times, used, last = [], [], {}
    actor = agent.actor(prefix, depth, compiled=compiled)
    device = module_device(agent.policy)

    def decide(td: TensorDict) -> None:
        last["td"] = actor(td)
        agent.chunk(last["td"], compiled)

    # torch's Timer synchronises the accelerator around the timed call and holds this process's thread count;
    # the clone of the observation (its setup) is not timed, and each call's own two warm-up decisions are not
    # either. One decision per measurement keeps the ids each timed decision used.
    observation = observation.to(device)
    timer = Timer("decide(observation.clone())", globals={"decide": decide, "observation": observation},
                  num_threads=torch.get_num_threads())
    with set_exploration_type(ExplorationType.RANDOM), torch.inference_mode():
        for _ in range(warmup):
            decide(observation.clone())
        for _ in range(repeats):
            times.append(1000.0 * timer.timeit(1).median)
            used.append(_ids_used(last["td"]))
    return times, used


def _ids_used(td: TensorDict) -> int:
    """The ids the first row wrote (its prefix before any ``PAD``); 0 for a raw chunk."""
    ids = td.get(ACTION_TOKENS_KEY, None)
    return 0 if ids is None else int((ids.reshape(-1, ids.shape[-1])[0] != PAD).sum())


def decision_latency(agent, observation: TensorDict, *, prefix: int | None = None, depth=None, repeats: int = 50,
                     warmup: int = 5, compiled: bool = False) -> float:
    """Median wall time (ms) of one decision at the batch of ``observation``: the agent's actor writes its
    decision (``k`` ids, or a raw chunk) and :meth:`~torchrl_oat.agent.Agent.chunk` turns it into the chunk,
    on the policy's device (ids move to the tokenizer's). ``depth``: an adaptive-depth rule instead of ``k``
    (its latency depends on the observation and on the ids it chooses: :func:`latency_by_depth`). ``compiled``:
    the compiled decision and decoding (the first decision, a warm-up one, compiles).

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
    times, _ = decision_times(agent, observation, prefix=prefix, depth=depth, repeats=repeats, warmup=warmup,
                              compiled=compiled)
    return float(torch.tensor(times).median())


def _round_robin(configs: dict, observation: TensorDict, rounds: int, repeats: int,
                 warmup: int) -> dict[str, list[tuple[list[float], list[int]]]]:
    """Each configuration's :func:`decision_times`, ``rounds`` times, round-robin."""
    samples = {name: [] for name in configs}
    for _ in range(rounds):
        for name, (agent, how, *compiled) in configs.items():
            rule = how if isinstance(how, DepthRule) else None
            samples[name].append(decision_times(agent, observation, prefix=None if rule else how, depth=rule,
                                                repeats=repeats, warmup=warmup, compiled=compiled == [True]))
    return samples


def latency_by_prefix(configs: dict, observation: TensorDict, *, rounds: int = 5, repeats: int = 20,
                      warmup: int = 2) -> dict[str, float]:
    """Median decision latency (ms) at the batch of ``observation`` of several ``name: (agent, k_or_rule)``
    configurations (a fixed prefix ``k``, or a :class:`~torchrl_oat.depth.DepthRule`; ``(agent, k, True)``: the
    compiled decision, :func:`decision_times`), measured round-robin
    (``rounds`` times ``repeats`` decisions each) so that load drifts on a shared machine affect them alike;
    the median is taken over the rounds' medians."""
    samples = _round_robin(configs, observation, rounds, repeats, warmup)
    return {name: float(torch.tensor([torch.tensor(t).median() for t, _ in v]).median())
            for name, v in samples.items()}


def latency_by_depth(configs: dict, observations: TensorDict, *, rounds: int = 3,
                     repeats: int = 5) -> dict[str, dict[int, float]]:
    """Per configuration, the median batch-1 wall time (ms) of its decisions by the ids each used, over the rows
    of ``observations [N]`` (round-robin as :func:`latency_by_prefix`): what a decision that ends at ``k`` ids
    costs under a rule (its tests, and the pass a rule reading the next id spends without sampling). Weighted
    by how often a rule chose each ``k`` on its own episodes, it is the rule's mean latency there; the plain
    mean over a fixed set of states would weight the ``k`` the rule chooses at *those* states instead.

    Examples:
        >>> import torch
        >>> from torchrl_oat.agent import TokenAgent
        >>> from torchrl_oat.depth import ConfidenceRule
        >>> from torchrl_oat.normalize import ActionNormalizer
        >>> from torchrl_oat.policy import TokenPolicy
        >>> from torchrl_oat.tokenizers import OATTokenizer
        >>> tok = OATTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=8, width=16, heads=2)
        >>> policy = TokenPolicy(obs_dim=39, num_tasks=1, vocab_size=tok.vocab_size, num_tokens=8, width=16, depth=1)
        >>> agent = TokenAgent(tok, policy, suite="metaworld", tasks=["coffee-pull"], num_exec=2)
        >>> obs = TensorDict({"observation_history": torch.zeros(2, 2, 39), "task": torch.ones(2, 1)}, [2])
        >>> list(latency_by_depth({"first": (agent, ConfidenceRule(0.0, reads="drawn"))}, obs, rounds=1)["first"])
        [1]
    """
    pooled: dict[str, dict[int, list[float]]] = {name: {} for name in configs}
    for r in range(observations.shape[0]):
        for name, runs in _round_robin(configs, observations[r : r + 1], rounds, repeats, 1).items():
            for times, used in runs:
                for t, k in zip(times, used, strict=True):
                    pooled[name].setdefault(k, []).append(t)
    return {name: {k: float(torch.tensor(t).median()) for k, t in sorted(by_k.items())}
            for name, by_k in pooled.items()}

