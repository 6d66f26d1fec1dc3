"""The layers point down: tokenizers and the TorchRL transforms import without any simulator."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# a None entry in sys.modules makes a package look uninstalled (import raises, find_spec returns None)
BLOCK = """
import sys
for name in ("mujoco", "metaworld", "robosuite", "dm_control", "gymnasium"):
    sys.modules[name] = None
"""


def test_tokenizers_import_without_simulators_or_the_training_loop():
    code = BLOCK + """
import torch
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.tokenizers import load_tokenizer
from torchrl_oat.tokenizers.factory import KINDS, build_tokenizer
from torchrl_oat.transforms import OATDetokenize, OATTokenize
norm = ActionNormalizer(-torch.ones(4), torch.ones(4))
for kind in KINDS:
    sizes = {"bin": {}, "fast": {}, "faster": {"width": 32, "patch_steps": 4}}
    tok = build_tokenizer(kind, norm, horizon=8, **sizes.get(kind, {"width": 32}))
    if kind == "fast":
        tok.fit(torch.rand(16, 8, 4) * 2 - 1)
    assert tok.decode(tok.encode(torch.zeros(2, 8, 4))).shape == (2, 8, 4)
assert "torchrl_oat.training" not in sys.modules and "torchrl_oat.demos" not in sys.modules
print("ok")
"""
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-3000:]


def test_the_blocker_blocks():
    proc = subprocess.run([sys.executable, "-c", BLOCK + "import mujoco"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode != 0 and "ModuleNotFoundError" in proc.stderr


def test_the_top_level_api_is_lazy():
    code = """
import sys
from torchrl_oat import OATTokenizer, build_tokenizer, ActionNormalizer
import torchrl_oat
assert "torchrl_oat.envs" not in sys.modules  # (torchrl itself loads mujoco when it is installed)
from torchrl_oat import make_env
assert make_env.__module__ == "torchrl_oat.envs"
print("ok")
"""
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-3000:]
