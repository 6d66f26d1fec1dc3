"""TensorDict keys shared by the envs, the data pipeline, the tokenizers' transforms and the policies.

The action-token keys are TorchRL's own VLA constants (``torchrl.data.vla``), so a TorchRL user finds the
ids and the decoded chunk where TorchRL's ``ActionTokenizerTransform`` would put them.

One decision's TensorDict, batch ``[*B]`` (an env step, a collector's batch or a training window)::

    observation                        [*B, O]      float32  the flat state          (env)
    observation_history                [*B, To, O]  float32  oldest first            (env transform / windows)
    task                               [*B, T]      float32  one-hot                 (env)
    task_id, reset_seed                [*B]         int64                            (env)
    vla_action
    ├── tokens                         [*B, k]      int64    ids, PAD after an end   (token policy)
    ├── token_log_prob                 [*B, k]      float32                          (token policy)
    ├── depth                          [*B]         int64    ids used (adaptive)     (stop head, depth rule)
    ├── chunk                          [*B, H, D]   float32  raw env units           (detokenizer / chunk policy)
    └── chunk_normalized               [*B, H, D]   float32  in [-1, 1]              (chunk policy, BC targets)
    action_log_prob                    [*B]         float32  sum of token_log_prob   (token policy)
    action                             [*B, D]      float32  the step's action       (env transform)
    next
    └── success, reward, done, ...     [*B, 1]               (env)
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
TOKEN_LOG_PROB_KEY = ("vla_action", "token_log_prob")
"""Per-token log-probabilities ``[*B, k]`` of the ids a token policy wrote (0 after a sequence's end)."""
LOG_PROB_KEY = "action_log_prob"
"""Their sum ``[*B]``: the log-probability of the whole id sequence (TorchRL's default log-prob key)."""
NORMALIZED_CHUNK_KEY = ("vla_action", "chunk_normalized")
"""The chunk in the normalised action space ``[*B, H, D]`` (what the regression loss compares)."""
STYLE = "style"
"""The strategy a demo episode's expert followed ``[*B]`` (int64; 0 = the plain expert)."""

__all__ = [
    "ACTION",
    "ACTION_CHUNK_KEY",
    "ACTION_IS_PAD_KEY",
    "ACTION_TOKENS_KEY",
    "DEPTH_KEY",
    "EPISODE",
    "LOG_PROB_KEY",
    "NORMALIZED_CHUNK_KEY",
    "OBS",
    "OBS_HISTORY",
    "PAD",
    "RESET_SEED",
    "STYLE",
    "SUCCESS",
    "TASK",
    "TASK_ID",
    "TOKEN_LOG_PROB_KEY",
]
