import pytest
import torch
from tensordict import TensorDict

from torchrl_oat.device import OnDevice, module_device, resolve_device
from torchrl_oat.policy import TokenPolicy

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_resolve_device_names_the_problem():
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="not a torch device name"):
        resolve_device("gpu0")
    with pytest.raises(ValueError, match="only cpu and cuda"):
        resolve_device("meta")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")


def test_on_device_bridge_passes_the_policy_outputs_and_attributes():
    torch.manual_seed(0)
    policy = TokenPolicy(obs_dim=3, num_tasks=1, vocab_size=16, num_tokens=4, width=16, depth=1).eval()
    td = TensorDict({"observation_history": torch.zeros(2, 2, 3), "task": torch.ones(2, 1)}, [2])
    bridged = OnDevice(policy)
    out = bridged(td.clone())
    assert out["vla_action", "tokens"].shape == (2, 4) and out.device in (None, torch.device("cpu"))
    assert bridged.num_tokens == 4 and module_device(bridged) == module_device(policy)


@CUDA
def test_bc_oat_quick_on_cuda(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "recipes/bc_oat.py", "--quick", "--device", "cuda", "--out",
                           str(tmp_path / "run"), "--demos-dir", str(tmp_path / "demos")], cwd=root,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "run" / "results.json").exists()
