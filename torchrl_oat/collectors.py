"""Trajectory collection on TorchRL's engines, for RL and evaluation alike.

Every engine yields batches of complete trajectories (TorchRL's ``trajs_per_batch``, flat ``"cat"`` layout:
trajectories contiguous, delimited by ``("next", "done")``), and steps the same envs: the envs are built from one
list of factories, and each env carries its own reset-seed stream, so the episodes a run sees do not depend on
the engine — only the order in which they complete does.

- ``local``: this process's policy steps one ``ParallelEnv`` (one process per env) — TorchRL's ``Collector``.
- ``multiproc``: ``workers`` processes (TorchRL's ``MultiSyncCollector``), each stepping its share of the envs
  serially with its own CPU copy of the policy. :func:`use_forkserver` (the recipes call it) starts them in
  about a second instead of ~5 s each.
- ``ray``: ``workers`` Ray actors (TorchRL's ``RayCollector``, on this machine or the cluster at ``ray_address``),
  each a ``Collector`` over its share of the envs. Its synchronous mode stacks the workers' batches, which must
  then have one shape: each worker (:class:`PaddedCollector`) pads its trajectories to
  ``trajs / workers × max_traj_len`` frames with a validity mask (:func:`pad_frames`), and :class:`Unpadded`
  drops the padding again.

After each update, :meth:`~torchrl.collectors.BaseCollector.update_policy_weights_` sends the policy's weights
to the workers (TorchRL's weight-update mechanism). A dead worker surfaces as TorchRL's or Ray's error; the
caller's checkpoint then resumes the run (see ``docs/scaling.md``).

Examples:
    >>> split_envs(list(range(8)), workers=2, group=2)
    [[0, 1, 2, 3], [4, 5, 6, 7]]
    >>> split_envs(list(range(6)), workers=2, group=2)
    Traceback (most recent call last):
    ...
    ValueError: 6 envs in groups of 2 do not split into 2 workers: use a number of envs divisible by 4
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from functools import partial

import torch
from tensordict import TensorDictBase, pad
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv
from torchrl.envs.utils import ExplorationType

COLLECTORS = ("local", "multiproc", "ray")
"""The collection engines."""
ENDLESS = 2**62
"""``total_frames`` of an endless ``RayCollector``."""
VALID_KEY = ("collector", "valid")
"""Marks the real frames of a padded worker batch."""
WORKER_MODULES = ("__main__", "torchrl_oat.agent", "torchrl_oat.collectors", "torchrl_oat.evaluation",
                  "torchrl_oat.rl", "metaworld")
"""What the fork server imports once for every ``multiproc`` worker (a missing one is skipped)."""


def use_forkserver(preload: Sequence[str] = WORKER_MODULES) -> None:
    """Start ``multiproc`` workers from a fork server that has imported ``preload`` once, instead of the start
    method TorchRL sets when it is imported (spawn): there every worker is a fresh interpreter that imports torch,
    TorchRL and this package (~5 s), and TorchRL starts its workers one after another, each start waiting for
    the last worker to read its arguments, so N workers take ~N × 5 s to start. A worker forked from the server
    starts in a fraction of a second, in a clean process (no threads inherited from this one), and receives its
    envs and policy pickled, as with spawn. The start method is process-wide: call this first, in a script's
    ``__main__`` block (the recipes do), before any worker starts.

    Examples:
        >>> import multiprocessing
        >>> use_forkserver()
        >>> multiprocessing.get_start_method()
        'forkserver'
    """
    multiprocessing.set_start_method("forkserver", force=True)
    multiprocessing.set_forkserver_preload(list(preload))


def split_envs(factories: Sequence, workers: int, group: int = 1) -> list[list]:
    """``factories`` in ``workers`` contiguous shares of equal size, each a whole number of ``group``s (the
    members of a GRPO group stay on one worker)."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if len(factories) % (workers * group):
        raise ValueError(f"{len(factories)} envs in groups of {group} do not split into {workers} workers: use a "
                         f"number of envs divisible by {workers * group}")
    size = len(factories) // workers
    return [list(factories[i : i + size]) for i in range(0, len(factories), size)]


def _build(factory: Callable[[], EnvBase]) -> EnvBase:
    return factory()


def batched_env(factories: Sequence[Callable[[], EnvBase]], parallel: bool = True) -> EnvBase:
    """The envs of ``factories`` stepped together: a ``ParallelEnv`` (one forked process per env) or a
    ``SerialEnv``. Their specs must agree, as the envs of one task set do (observations padded to the set's
    size): TorchRL then reads the specs from the first env alone, where a list of distinct constructors has it
    build every env once more in this process only to read them.

    Examples:
        >>> from torchrl_oat.envs import make_env
        >>> tasks = ["coffee-pull", "box-close"]
        >>> env = batched_env([partial(make_env, "metaworld", t, tasks=tasks) for t in tasks], parallel=False)
        >>> env.reset()["task"].argmax(-1).tolist()
        [0, 1]
        >>> env.close()
    """
    kwargs = [{"factory": factory} for factory in factories]
    if parallel:
        return ParallelEnv(len(kwargs), _build, create_env_kwargs=kwargs, mp_start_method="fork")
    return SerialEnv(len(kwargs), _build, create_env_kwargs=kwargs)


def serial_env(factories: Sequence[Callable[[], EnvBase]], seed: int | None = None) -> EnvBase:
    """One worker's envs, stepped in its own process; built there, so ``seed`` (if given) seeds the torch
    generator its policy copy samples from."""
    if seed is not None:
        torch.manual_seed(seed)
    return batched_env(factories, parallel=False)


def pad_frames(batch: TensorDictBase, length: int) -> TensorDictBase:
    """A flat batch of trajectories ``[N]`` padded to ``[length]``, with :data:`VALID_KEY` marking its frames."""
    if batch.shape[0] > length:
        raise ValueError(f"a worker batch of {batch.shape[0]} frames exceeds the {length} frames it is padded to: "
                         f"max_traj_len is too small for these episodes")
    batch = batch.clone(False).set(VALID_KEY, torch.ones(batch.shape, dtype=torch.bool))
    return pad(batch, [0, length - batch.shape[0]])


class PaddedCollector(Collector):
    """A ``Collector`` whose batches of complete trajectories are padded to ``pad_to`` frames (a ``postproc``
    would not do: TorchRL applies it to the raw frames, before it assembles the trajectories)."""

    def __init__(self, *args, pad_to: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.pad_to = pad_to

    def next(self):
        out = super().next()
        return None if out is None else pad_frames(out, self.pad_to)


class Unpadded:
    """A ``RayCollector`` whose stacked, padded batches ``[W, L]`` come out flat and without padding; the rest of
    the collector's interface (``update_policy_weights_``, ``shutdown``...) passes through."""

    def __init__(self, collector):
        self.collector = collector

    def __iter__(self):
        for batch in self.collector:  # [W, L]
            ids = batch.get(("collector", "traj_ids"), None)
            if ids is not None:  # each worker numbers its own trajectories: make the ids unique across workers
                batch.set(("collector", "traj_ids"), ids + torch.arange(batch.shape[0])[:, None] * 2**40)
            batch = batch.reshape(-1)
            yield batch[batch.get(VALID_KEY)].exclude(VALID_KEY)

    def __getattr__(self, name):
        return getattr(self.collector, name)


def make_collector(
    factories: Sequence[Callable[[], EnvBase]],
    policy: nn.Module,
    *,
    trajs_per_batch: int,
    collector: str = "local",
    workers: int = 2,
    group: int = 1,
    device: torch.device | str = "cpu",
    exploration: ExplorationType = ExplorationType.RANDOM,
    parallel: bool = True,
    max_traj_len: int | None = None,
    ray_address: str | None = None,
    seed: int | None = None,
):
    """A TorchRL collector stepping the envs of ``factories`` with ``policy``, yielding ``trajs_per_batch``
    complete trajectories a batch (flat, ``"cat"`` layout) on the CPU.

    Args:
        factories: one env constructor per env (picklable for ``multiproc`` and ``ray``).
        policy: a TensorDict module (on ``device`` for ``local``; workers act with CPU copies).
        trajs_per_batch: complete trajectories per yielded batch (split evenly over the workers).
        collector: ``local``, ``multiproc`` or ``ray``.
        workers: collection processes / Ray actors (``multiproc``, ``ray``).
        group: envs that must stay on one worker (GRPO's group size).
        device: where ``policy`` acts (``local``).
        exploration: TorchRL exploration type of the collection.
        parallel: ``local`` only: ``ParallelEnv`` (one process per env) or ``SerialEnv``.
        max_traj_len: ``ray`` only (required): the most steps (decisions) an episode can take.
        ray_address: the Ray cluster to join (default: start a local one).
        seed: ``multiproc`` and ``ray``: worker ``w`` seeds the generator its policy samples from with
            ``seed + w``, so what they draw depends on the seed and the number of workers, not on the process
            (default: unseeded). ``local`` samples in this process: seed it there.
    """
    if collector not in COLLECTORS:
        raise ValueError(f"collector must be one of {', '.join(COLLECTORS)}, got {collector!r}")
    common = {"total_frames": -1, "exploration_type": exploration, "env_device": "cpu", "storing_device": "cpu"}
    if collector == "local":
        env = batched_env(factories, parallel)
        return Collector(env, policy, frames_per_batch=len(factories), trajs_per_batch=trajs_per_batch,
                         traj_format="cat", auto_register_policy_transforms=False, policy_device=device, **common)
    shares = split_envs(factories, workers, group)
    if trajs_per_batch % workers:
        raise ValueError(f"{trajs_per_batch} trajectories a batch do not split over {workers} workers")
    envs = [partial(serial_env, share, seed=None if seed is None else seed + w) for w, share in enumerate(shares)]
    if collector == "multiproc":
        return MultiSyncCollector(envs, policy, frames_per_batch=len(factories), trajs_per_batch=trajs_per_batch,
                                  traj_format="cat", policy_device="cpu", **common)
    try:
        import ray
        from torchrl.collectors.distributed import RayCollector
    except ImportError as err:
        raise ImportError("collector 'ray' needs Ray: pip install 'torchrl-oat[ray]'") from err
    if max_traj_len is None:
        raise ValueError("collector 'ray' needs max_traj_len (its workers' batches are padded to one shape)")
    per_worker = {"trajs_per_batch": trajs_per_batch // workers, "traj_format": "cat",
                  "auto_register_policy_transforms": False,  # (RayCollector passes the frames and devices)
                  "pad_to": trajs_per_batch // workers * max_traj_len}
    if not ray.is_initialized():  # this process owns the runtime: TorchRL's collectors then never shut it down
        ray.init(address=ray_address)  # (None: a local Ray on this machine)
    # one CPU per actor, as TorchRL asks, where the cluster has them; on a small machine a share of its CPUs, with
    # room left for TorchRL's weight-sync machinery (2 one-CPU actors on 2 CPUs never finished construction)
    cpus = min(1.0, float(ray.cluster_resources().get("CPU", 1)) / (workers + 1))
    ray_collector = RayCollector(envs, policy, collector_class=PaddedCollector, collector_kwargs=per_worker,
                                 num_collectors=workers, sync=True, frames_per_batch=len(factories),
                                 total_frames=ENDLESS,  # (its sync iterator stops at once on -1, torchrl 0.14.1)
                                 exploration_type=exploration, policy_device="cpu",
                                 remote_configs={"num_cpus": cpus},
                                 env_device="cpu", storing_device="cpu")
    ray_collector.update_policy_weights_()  # starts TorchRL's weight synchronisation with the actors
    return Unpadded(ray_collector)


__all__ = ["COLLECTORS", "VALID_KEY", "PaddedCollector", "Unpadded", "batched_env", "make_collector", "pad_frames",
           "serial_env", "split_envs"]
