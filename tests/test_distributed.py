"""Data-parallel training under torchrun (2 CPU ranks, gloo): the ranks agree, match one process on the combined
batch, only rank 0 writes, and a run whose rank is SIGKILLed resumes exactly."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_oat import distributed

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = "tests/scripts/ddp_fit.py"
STEPS = 10


def launch(*args, ranks=2, check=True):
    head = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(ranks)] \
        if ranks > 1 else [sys.executable]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([*head, *args], cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    if check:
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def result(out: Path, rank: int) -> dict:
    return torch.load(out / f"rank{rank}.pt", weights_only=True)


def max_difference(a: dict, b: dict) -> float:
    return max(float((a["params"][k] - b["params"][k]).abs().max()) for k in a["params"])


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp")
    launch(SCRIPT, str(out), "--steps", str(STEPS))
    return out


def test_the_ranks_agree_and_match_one_process_on_the_combined_batch(two_ranks, tmp_path):
    rank0, rank1 = result(two_ranks, 0), result(two_ranks, 1)
    assert rank0["world"] == 2 and rank0["step"] == rank1["step"] == STEPS
    assert max_difference(rank0, rank1) == 0.0  # DDP keeps the replicas identical
    assert rank0["rng"] != rank1["rng"]  # each rank has its own random stream
    launch(SCRIPT, str(tmp_path), "--steps", str(STEPS), ranks=1)
    single = result(tmp_path, 0)
    assert single["world"] == 1
    # the mean of the two halves' gradients is the combined batch's: only float summation order differs
    assert max_difference(rank0, single) < 1e-4


def test_only_rank_0_writes_the_checkpoint(two_ranks):
    assert not (two_ranks / "writes-rank1").exists()
    assert (two_ranks / "writes-rank0").read_text().split() == ["2", "4", "6", "8", "10"]


def test_a_run_whose_rank_is_killed_resumes_exactly(two_ranks, tmp_path):
    killed = launch(SCRIPT, str(tmp_path), "--steps", str(STEPS), "--die-at", "5", check=False)
    assert killed.returncode != 0 and "SIGKILL" in killed.stderr
    assert torch.load(tmp_path / "fit.ckpt", weights_only=True)["step"] == 4  # the last completed checkpoint
    launch(SCRIPT, str(tmp_path), "--steps", str(STEPS), "--resume")
    # every rank's RNG state travels in the checkpoint: the resumed run equals the uninterrupted one bit for bit
    assert max_difference(result(tmp_path, 0), result(two_ranks, 0)) == 0.0
    assert result(tmp_path, 1)["rng"] == result(two_ranks, 1)["rng"]


def test_a_checkpoint_resumes_only_with_its_world_size(two_ranks, tmp_path):
    (tmp_path / "fit.ckpt").write_bytes((two_ranks / "fit.ckpt").read_bytes())
    proc = launch(SCRIPT, str(tmp_path), "--steps", str(STEPS), "--resume", ranks=1, check=False)
    assert proc.returncode != 0 and "written by a run of 2 rank(s)" in proc.stderr


def test_the_bc_recipe_trains_data_parallel_and_rank_0_alone_reports(mw_demos_dir, tmp_path):
    out = tmp_path / "run"
    proc = launch("recipes/bc_oat.py", "--quick", "--tokenizer", "bin", "--tasks", "coffee-pull,box-close",
                  "--demos-dir", str(mw_demos_dir), "--demos-per-task", "4", "--out", str(out), "--prefixes", "128",
                  "--num-envs", "2")
    assert proc.stdout.count("results ->") == 1  # one report, from rank 0
    results = json.loads((out / "results.json").read_text())
    assert results["ranks"] == 2 and (out / "agent.pt").exists()


def test_a_world_of_one_is_a_plain_process():
    assert not distributed.active() and distributed.gather(3) == [3] and not distributed.any_rank(False)
    assert distributed.mean_over_ranks({"loss": 2.0}) == {"loss": 2.0} and distributed.local_batch(7) == 7
