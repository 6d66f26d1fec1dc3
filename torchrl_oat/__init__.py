"""torchrl_oat: Ordered Action Tokenization (OAT) for TorchRL.

The public API in one place, imported lazily, so that ``from torchrl_oat import OATTokenizer`` loads the
tokenizers alone (no simulator, no training loop) and ``from torchrl_oat import make_env`` loads MuJoCo only
then.

Examples:
    >>> import torchrl_oat
    >>> torchrl_oat.OATTokenizer.kind, torchrl_oat.PAD
    ('oat', -1)
    >>> sorted(set(torchrl_oat.__all__) - set(dir(torchrl_oat)))
    []
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    # tokenizers (no simulator needed)
    "torchrl_oat.tokenizers": ["ChunkTokenizer", "OATTokenizer", "OATxTokenizer", "QueSTTokenizer", "BinTokenizer",
                               "FASTTokenizer", "load_tokenizer"],
    "torchrl_oat.tokenizers.factory": ["build_tokenizer"],
    "torchrl_oat.normalize": ["ActionNormalizer"],
    "torchrl_oat.keys": ["PAD"],
    "torchrl_oat.transforms": ["OATTokenize", "OATDetokenize", "ExecuteChunk"],
    # a trained agent (one file), policies, losses, training
    "torchrl_oat.agent": ["TokenAgent", "ChunkAgent", "load_agent"],
    "torchrl_oat.policy": ["TokenPolicy", "PrefixActor"],
    "torchrl_oat.policy_config": ["TokenPolicyConfig"],
    "torchrl_oat.depth": ["AdaptiveActor", "ConfidenceRule", "RefinementRule"],
    "torchrl_oat.chunk_policy": ["ChunkPolicy"],
    "torchrl_oat.objectives": ["TokenBCLoss", "TokenPPOLoss"],
    "torchrl_oat.training": ["TrainConfig", "fit"],
    "torchrl_oat.tokenizer_training": ["train_tokenizer"],
    "torchrl_oat.bc": ["train_policy"],
    # simulators, data, evaluation, RL
    "torchrl_oat.envs": ["make_env"],
    "torchrl_oat.demos": ["ensure_demos", "generate_demos", "load_demos"],
    "torchrl_oat.windows": ["DemoWindows"],
    "torchrl_oat.evaluation": ["evaluate_agent"],
    "torchrl_oat.rl_config": ["RLConfig"],
    "torchrl_oat.rl": ["finetune"],
    "torchrl_oat.stats": ["success_interval", "mean_interval", "paired_difference"],
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module 'torchrl_oat' has no attribute {name!r}")
    value = getattr(importlib.import_module(_WHERE[name]), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
