"""Training windows over demos: observation history ``[To, O]`` + future action chunk ``[H, D]`` + pad mask.

Every demo step is a window. TorchRL's own data transforms build them, boundary-aware (they read
``("next", "done")`` and never cross an episode): :class:`~torchrl.envs.transforms.CatFrames` stacks the
history (padded at an episode's start by repeating its first observation) and
:class:`~torchrl.envs.transforms.ActionChunkTransform` gathers the chunk (padded at its end by repeating the
last action, flagged in ``action_is_pad``). The windows are computed once and served by a
``TensorDictReplayBuffer``, so batches are plain random draws and further transforms (``OATTokenize``) can be
appended to the buffer.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> done = torch.tensor([0, 0, 1, 0, 1], dtype=torch.bool)[:, None]
    >>> data = TensorDict({"observation": torch.arange(5.0)[:, None], "action": torch.arange(5.0)[:, None],
    ...     "task": torch.ones(5, 1), "task_id": torch.zeros(5, dtype=torch.long),
    ...     "episode": torch.tensor([0, 0, 0, 1, 1]), ("next", "done"): done}, [5])
    >>> w = make_windows(data, obs_horizon=2, horizon=3)
    >>> w["vla_action", "chunk"][..., 0]
    tensor([[0., 1., 2.],
            [1., 2., 2.],
            [2., 2., 2.],
            [3., 4., 4.],
            [4., 4., 4.]])
    >>> w["observation_history"][3, :, 0]  # episode 1 starts at step 3: its history repeats obs 3
    tensor([3., 3.])
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.envs import ActionChunkTransform, CatFrames, Transform

from torchrl_oat import keys
from torchrl_oat.demos import Demos


def make_windows(data: TensorDict, *, obs_horizon: int = 2, horizon: int = 32) -> TensorDict:
    """Compute one window per transition of flat demo ``data [N]``.

    Returns:
        A TensorDict ``[N]`` with ``observation_history [N, To, O]``, ``("vla_action", "chunk") [N, H, D]``,
        ``action_is_pad [N, H]`` (True where the chunk ran past its episode's end), ``task [N, T]``,
        ``task_id [N]`` and ``episode [N]``.
    """
    if obs_horizon < 1 or horizon < 1:
        raise ValueError(f"obs_horizon and horizon must be >= 1, got {obs_horizon}, {horizon}")
    if ("next", "done") not in data.keys(include_nested=True):
        raise ValueError("demo data needs ('next', 'done') to find episode boundaries")
    # the transforms work on time-structured data [1, N]
    seq = data.select(keys.OBS, keys.ACTION, ("next", "done")).unsqueeze(0)
    seq.refine_names(..., "time")
    seq.set(keys.OBS_HISTORY, seq.get(keys.OBS).unsqueeze(-2))  # [1, N, 1, O]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        seq = CatFrames(N=obs_horizon, dim=-2, in_keys=[keys.OBS_HISTORY], padding="same")(seq)
        seq = ActionChunkTransform(chunk_size=horizon)(seq)
    out = seq.squeeze(0).select(keys.OBS_HISTORY, keys.ACTION_CHUNK_KEY, keys.ACTION_IS_PAD_KEY)
    out.rename_(None)
    for key in (keys.TASK, keys.TASK_ID, keys.EPISODE):
        out.set(key, data.get(key))
    return out


def split_episodes(data: TensorDict, *, val_fraction: float = 0.1, seed: int = 0) -> tuple[list[int], list[int]]:
    """Episode-level train/val split, drawn per task (each task with >= 2 episodes gets >= 1 val episode).

    Returns:
        ``(train_episodes, val_episodes)``, sorted episode ids.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    starts = data["step"] == 0 if "step" in data.keys() else _episode_starts(data)
    episode, task = data[keys.EPISODE][starts], data[keys.TASK_ID][starts]
    rng = np.random.default_rng(seed)
    train, val = [], []
    for t in task.unique().tolist():
        eps = episode[task == t].tolist()
        n_val = 0 if val_fraction == 0 or len(eps) < 2 else max(1, round(val_fraction * len(eps)))
        chosen = set(rng.choice(eps, size=n_val, replace=False).tolist())
        val += [e for e in eps if e in chosen]
        train += [e for e in eps if e not in chosen]
    return sorted(train), sorted(val)


def _episode_starts(data: TensorDict) -> torch.Tensor:
    ep = data[keys.EPISODE]
    return torch.cat([torch.ones(1, dtype=torch.bool), ep[1:] != ep[:-1]])


IMBALANCE = 2.0
"""``balance_tasks=None`` balances the tasks when the largest has more than this many times the train windows
of the smallest (MetaWorld MT4: 1.5, uniform; dm_control's scripted set: 17, balanced)."""


HORIZON = 32
"""The default chunk length ``H`` (actions per window)."""
NUM_EXEC = 16
"""The default actions executed per decision, of the ``H`` of a chunk (the paper's 16 of 32)."""


class DemoWindows:
    """Windows over a demo set with an episode-level train/val split.

    Args:
        demos: the loaded demos.
        obs_horizon: ``To``, observations per window (default 2).
        horizon: ``H``, actions per chunk (default 32).
        val_fraction: share of each task's episodes held out for validation.
        seed: seeds the split.
        balance_tasks: draw training batches so that every task weighs the same (:class:`TaskBalancedSampler`)
            rather than uniformly over windows, where long episodes weigh more. ``None``: when the tasks' train
            window counts differ by more than :data:`IMBALANCE` times.

    Attributes:
        train, val: the windows of the train and validation episodes (TensorDicts ``[N_split]``).
        suite: the simulator suite of the demos (their ``meta["suite"]``).
        train_actions: the raw actions of the train episodes ``[N_train, D]`` (to fit normalisers on).
    """

    def __init__(self, demos: Demos, *, obs_horizon: int = 2, horizon: int = HORIZON, val_fraction: float = 0.1,
                 seed: int = 0, balance_tasks: bool | None = None):
        self.obs_horizon, self.horizon = obs_horizon, horizon
        self.suite: str | None = demos.meta.get("suite")
        """The simulator suite the demos come from (``None`` if the demos do not say)."""
        self.train_episodes, self.val_episodes = split_episodes(demos.data, val_fraction=val_fraction, seed=seed)
        windows = make_windows(demos.data, obs_horizon=obs_horizon, horizon=horizon)
        in_train = torch.isin(windows[keys.EPISODE], torch.tensor(self.train_episodes))
        self.train, self.val = windows[in_train], windows[~in_train]
        self.train_actions = demos.data[keys.ACTION][in_train]
        counts = torch.bincount(self.train[keys.TASK_ID])
        counts = counts[counts > 0]
        self.task_imbalance = float(counts.max() / counts.min()) if len(counts) else 1.0
        """Largest over smallest train window count per task."""
        self.balance_tasks = self.task_imbalance > IMBALANCE if balance_tasks is None else balance_tasks
        """Whether training batches weigh every task the same."""

    def buffer(self, split: str = "train", *, batch_size: int = 256,
               transform: Transform | None = None) -> TensorDictReplayBuffer:
        """A replay buffer that samples random windows of ``split`` (``"train"`` or ``"val"``).

        Sampling draws from torch's global generator: seed it (``torch.manual_seed``) for reproducible batches.
        """
        windows = {"train": self.train, "val": self.val}.get(split)
        if windows is None:
            raise ValueError(f"split must be 'train' or 'val', got {split!r}")
        if windows.shape[0] == 0:
            raise ValueError(f"the {split} split has no windows")
        return sample_buffer(windows, batch_size=batch_size, transform=transform, balance=self.balance_tasks)


class TaskBalancedSampler(Sampler):
    """Draws rows with replacement so that every task is drawn equally often, rows uniformly within a task.

    (TorchRL's ``PrioritizedSampler`` would do it with per-row priorities, but needs a compiled sum tree that
    the CPU wheel does not ship; the weights here never change, so ``torch.multinomial`` is all it takes.)

    Args:
        task_ids: ``[N]`` the task of each stored row.

    Examples:
        >>> sampler = TaskBalancedSampler(torch.tensor([0] * 90 + [1] * 10))
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> index, _ = sampler.sample(None, 10000)
        >>> round((index >= 90).float().mean().item(), 1)
        0.5
    """

    def __init__(self, task_ids: torch.Tensor):
        super().__init__()
        counts = torch.bincount(task_ids)
        self.weights = 1.0 / counts[task_ids].double()  # [N]

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        return torch.multinomial(self.weights, batch_size, replacement=True), {}

    # the weights derive from the data the buffer is built with: no state of its own to save or restore
    def _empty(self) -> None:
        pass

    def dumps(self, path) -> None:
        pass

    def loads(self, path) -> None:
        pass

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        pass


def sample_buffer(data: TensorDict, *, batch_size: int, transform: Transform | None = None,
                  balance: bool = False) -> TensorDictReplayBuffer:
    """A replay buffer holding ``data [N]`` in memory that samples ``batch_size`` random rows (with replacement);
    ``balance``: every task (the ``task`` one-hot) equally often (:class:`TaskBalancedSampler`).

    Sampling draws from torch's global generator: seed it (``torch.manual_seed``) for reproducible batches.
    """
    sampler = TaskBalancedSampler(data[keys.TASK].argmax(-1)) if balance else RandomSampler()
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]), sampler=sampler,
                                    batch_size=batch_size, transform=transform)
    buffer.extend(data)
    return buffer
