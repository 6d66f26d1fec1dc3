"""``RLConfig``: the hyper-parameters of token-space RL fine-tuning (:func:`torchrl_oat.rl.finetune`).

Examples:
    >>> RLConfig().trajs_per_iter, RLConfig(algo="ppo").lr   # each algorithm's own defaults
    (128, 0.0001)
    >>> run_fields({**vars(RLConfig()), "workers": 8}) == run_fields(vars(RLConfig()))   # how it collects
    True
    >>> older = {k: v for k, v in vars(RLConfig()).items() if k != "cost_solved_groups"}
    >>> run_fields(older) == run_fields(vars(RLConfig()))   # a field added since counts at its default
    True
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from torchrl_oat.collectors import COLLECTORS
from torchrl_oat.transforms import REWARDS

ALGOS = ("grpo", "ppo")
ALGO_DEFAULTS = {"grpo": {"trajs_per_iter": 128, "lr": 5e-5}, "ppo": {"trajs_per_iter": 64, "lr": 1e-4}}
"""The iteration size and learning rate each algorithm gets when :class:`RLConfig` leaves them unset. GRPO
drops every group whose members all succeed or all fail (about half of them on MetaWorld), so it needs more
trajectories per update and smaller steps than PPO, whose critic gives every trajectory a signal."""


@dataclass
class RLConfig:
    """Hyper-parameters of :func:`~torchrl_oat.rl.finetune`."""

    algo: str = "grpo"
    """``grpo`` (group-relative advantages, no critic) or ``ppo`` (critic + GAE)."""
    num_tokens: int | None = None
    """``k``, the ids per decision the policy acts (and is trained) with (default: all ``K``)."""
    reward: str = "success"
    """``success`` (sparse: 1 at the succeeding decision) or ``sum`` (the env's dense reward summed over the chunk)."""
    group_size: int = 8
    """``G``, rollouts per initial state (GRPO; PPO uses independent envs)."""
    num_envs: int = 16
    """Envs stepped together (a multiple of ``group_size`` for GRPO)."""
    trajs_per_iter: int | None = None
    """Complete trajectories collected per iteration (default: the algorithm's, :data:`ALGO_DEFAULTS`)."""
    epochs: int = 4
    """Passes over an iteration's decisions."""
    minibatch: int = 128
    """Decisions per gradient step."""
    lr: float | None = None
    """Adam learning rate of the policy (default: the algorithm's, :data:`ALGO_DEFAULTS`)."""
    stop_lr: float = 3e-3
    """Adam learning rate of a stop head (learned depth): a fresh linear map (``d`` weights and a bias) whose logit
    would move by only ~0.05–0.1 in a thousand updates at the policy's rate."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critic (PPO)."""
    clip_low: float = 0.2
    """Lower ratio clip ``1 - clip_low``."""
    clip_high: float = 0.28
    """Upper ratio clip ``1 + clip_high`` (above ``clip_low``: DAPO's clip-higher)."""
    kl_coef: float = 0.0
    """Weight of the KL penalty to the frozen starting policy (0: none)."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus (0: none)."""
    token_cost: float = 0.0
    """``λ``: a decision that writes ``k`` of the ``K`` ids pays ``λ k / K`` (see the module; 0: no cost)."""
    cost_solved_groups: bool = True
    """With a token cost, GRPO also trains on the groups whose members all succeed: their ids are all they can
    still save, so the cost alone moves them (towards stopping earlier). ``False``: only groups whose successes
    differ train, and the cost acts beside a success signal, never alone."""
    gamma: float = 0.99
    """Discount per decision (PPO's GAE)."""
    lmbda: float = 0.95
    """GAE lambda (PPO)."""
    grad_clip: float = 1.0
    """Gradient-norm clipping."""
    iterations: int = 100
    """Collect-and-update iterations."""
    max_seconds: float | None = None
    """Stop after this much training time (collection + updates, not the evaluations)."""
    num_exec: int | None = None
    """``n``, actions executed per decision (default: the agent's)."""
    max_steps: int | None = None
    """Simulator steps per episode (default: the suite's)."""
    parallel: bool = True
    """``local`` collection: ``ParallelEnv`` (one process per env) or ``SerialEnv``."""
    collector: str = "local"
    """The collection engine (:mod:`torchrl_oat.collectors`): ``local`` (one ``ParallelEnv``), ``multiproc``
    (TorchRL's ``MultiSyncCollector``) or ``ray`` (TorchRL's ``RayCollector``); the same episodes under each."""
    workers: int = 2
    """Collection processes / Ray actors (``multiproc``, ``ray``), each stepping ``num_envs / workers`` envs."""
    ray_address: str | None = None
    """The Ray cluster to join (``ray``; default: a local one)."""
    progress: bool = True
    """Show a tqdm bar."""

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {', '.join(ALGOS)}, got {self.algo!r}")
        if self.collector not in COLLECTORS:
            raise ValueError(f"collector must be one of {', '.join(COLLECTORS)}, got {self.collector!r}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {', '.join(REWARDS)}, got {self.reward!r}")
        for name, value in ALGO_DEFAULTS[self.algo].items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.algo == "grpo" and (self.group_size < 2 or self.num_envs % self.group_size):
            raise ValueError(f"GRPO needs group_size >= 2 dividing num_envs, got group_size={self.group_size}, "
                             f"num_envs={self.num_envs}")
        for name in ("num_envs", "trajs_per_iter", "epochs", "minibatch", "iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.stop_lr <= 0:
            raise ValueError(f"stop_lr must be > 0, got {self.stop_lr}")
        if self.token_cost < 0:
            raise ValueError(f"token_cost must be >= 0, got {self.token_cost}")
        if not 0 < self.clip_low < 1 or self.clip_high <= 0:
            raise ValueError(f"clip_low must be in (0, 1) and clip_high > 0, got {self.clip_low}, {self.clip_high}")


EXECUTION_FIELDS = ("parallel", "collector", "workers", "ray_address", "progress")
"""RLConfig fields that change how a run executes, not what it computes."""


def run_fields(config: dict) -> dict:
    """The fields of an ``asdict(RLConfig)`` that a resumed run must share with the one it resumes (how it
    collects may change); a field the config predates counts at its default."""
    defaults = {f.name: f.default for f in fields(RLConfig)}
    return {k: v for k, v in {**defaults, **config}.items() if k not in EXECUTION_FIELDS}
