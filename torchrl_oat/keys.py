"""TensorDict keys shared by the envs, the data pipeline, the tokenizers' transforms and the policies.

The action-token keys are TorchRL's own VLA constants (``torchrl.data.vla``), so a TorchRL user finds the
ids and the decoded chunk where TorchRL's ``ActionTokenizerTransform`` would put them.
"""

from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, ACTION_TOKENS_KEY

OBS = "observation"
"""Flat state observation ``[*B, O]`` (float32)."""
OBS_HISTORY = "observation_history"
"""The last ``To`` observations ``[*B, To, O]``, oldest first (training windows, history-aware envs)."""
TASK = "task"
"""One-hot task identity ``[*B, T]`` (float32), so one policy can serve a task set."""
TASK_ID = "task_id"
"""Integer task index ``[*B]`` into the env's task set."""
RESET_SEED = "reset_seed"
"""The seed an episode's initial state was drawn from ``[*B]`` (int64); pass it to ``env.reset`` to restore it."""
SUCCESS = "success"
"""Task success at this step ``[*B, 1]`` (bool)."""
EPISODE = "episode"
"""Integer episode id ``[*B]`` in a demo buffer."""
PAD = -1
"""Padding id after a variable-length token sequence's end (a suffix only; FAST's ``encode`` writes it)."""
ACTION = "action"
"""Continuous action ``[*B, D]`` in raw env units."""
DEPTH_KEY = ("vla_action", "depth")
"""The number of ids an adaptive-depth decision used ``[*B]`` (int64)."""
STYLE = "style"
"""The strategy a demo episode's expert followed ``[*B]`` (int64; 0 = the plain expert)."""

__all__ = [
    "ACTION",
    "ACTION_CHUNK_KEY",
    "ACTION_IS_PAD_KEY",
    "ACTION_TOKENS_KEY",
    "DEPTH_KEY",
    "EPISODE",
    "OBS",
    "OBS_HISTORY",
    "PAD",
    "RESET_SEED",
    "STYLE",
    "SUCCESS",
    "TASK",
    "TASK_ID",
]
