"""Each recipe end to end on tiny budgets: once as its command line (``cli``: the script run as ``__main__`` with
its flags in ``sys.argv``, its ``if __name__ == "__main__"`` block included), and its further runs (reruns that
resume, other flags) through its ``main`` (``here``). Both run in this process, where they skip the ~6 s of
imports a fresh interpreter pays; the main job, ``bc_oat.py``, also runs as a subprocess, exactly as ``make bc``
runs it (``run``)."""

import contextlib
import importlib.util
import io
import json
import logging
import os
import runpy
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(*args, timeout=600):
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


@contextlib.contextmanager
def in_this_process():
    """Captures what a recipe run here prints (yields the buffer) and puts back what recipes set: torch's thread
    count and global generator, the logging configuration, ``sys.argv``."""
    import torch

    root, argv = logging.getLogger(), sys.argv[:]
    handlers, level, torchrl = root.handlers[:], root.level, logging.getLogger("torchrl").level
    threads, rng = torch.get_num_threads(), torch.random.get_rng_state()
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            yield printed
    finally:
        sys.argv = argv
        root.handlers[:] = handlers
        root.setLevel(level)
        logging.getLogger("torchrl").setLevel(torchrl)
        torch.set_num_threads(threads)
        torch.random.set_rng_state(rng)


def cli(script: str, *flags: str) -> str:
    """``python <script> <flags>`` in this process: the script runs as ``__main__`` with ``sys.argv`` set, so its
    command-line block and tyro's parsing run as a user's command does; returns what it printed."""
    with in_this_process() as printed:
        sys.argv = [script, *flags]
        runpy.run_path(str(ROOT / script), run_name="__main__")
    return printed.getvalue()


def recipe(name: str):
    """A recipe script imported as a module ``recipe_<name>`` (each script's ``main(Args)`` is its whole command
    line)."""
    if f"recipe_{name}" not in sys.modules:
        spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # its dataclasses resolve their annotations through it
        spec.loader.exec_module(module)
    return sys.modules[f"recipe_{name}"]


def here(name: str, *flags: str) -> str:
    """A recipe's ``main`` on ``flags`` parsed as its command line, in this process; returns what it printed."""
    import tyro

    module = recipe(name)
    with in_this_process() as printed:
        module.main(tyro.cli(module.Args, args=list(flags)))
    return printed.getvalue()


def refusal(name: str, *flags: str) -> str:
    """What the recipe says when it refuses ``flags``, run in this process: the checks come before any work, and
    a subprocess per bad flag costs its ~8 s of imports (``test_bc_oat_refuses_in_a_subprocess_too`` checks
    that the command line's exit status and stderr carry the same message)."""
    with pytest.raises((SystemExit, ValueError, FileNotFoundError)) as err:
        here(name, *flags)
    assert not isinstance(err.value, SystemExit) or err.value.code not in (0, None)
    return str(err.value if not isinstance(err.value, SystemExit) else err.value.code)


def test_generate_demos_recipe(tmp_path):
    out = cli("recipes/generate_demos.py", "--suite", "metaworld", "--tasks", "coffee-pull", "--episodes", "2",
              "--out", str(tmp_path / "d"))
    assert "| coffee-pull-v3 | 1.000 | 2 | 2 |" in out and "steps/s" in out
    assert json.loads((tmp_path / "d" / "meta.json").read_text())["episodes_kept"] == {"coffee-pull-v3": 2}


@pytest.fixture(scope="module")
def tokenizer_files(mw_demos_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("tok")
    files = []
    for kind in ("oat", "oatx", "quest", "faster", "bin", "fast"):
        path = out / f"{kind}.pt"
        flags = ("--tokenizer", kind, "--demos", str(mw_demos_dir), "--out", str(path), "--quick")
        flags += ("--train-fields", "lr=1e-3,warmup=2") if kind == "quest" else ()
        printed = cli("recipes/train_tokenizer.py", *flags) if kind == "oat" else here("train_tokenizer", *flags)
        assert f"{kind}: K=" in printed and "validation MSE by prefix: k=" in printed and path.exists()
        assert "on the first 16 actions: k=" in printed
        summary = json.loads(path.with_suffix(".json").read_text())  # what was printed, kept beside the file
        assert summary["val_executed_mse_by_prefix"].keys() == summary["val_mse_by_prefix"].keys()
        assert summary["kind"] == kind and summary["val_windows"] > 0 and summary["train_seconds"] >= 0
        assert summary["batch_size"] == ({"faster": 256, "bin": None, "fast": None}.get(kind, 64))
        assert all(v >= 0 for v in summary["val_mse_by_prefix"].values())
        if kind == "oat":
            assert list(summary["val_mse_by_prefix"]) == ["1", "2", "4", "8"]
        if kind == "quest":  # the training overrides are applied and recorded; --quick keeps its short run
            assert summary["overrides"] | {"lr": 1e-3, "steps": 20} == summary["overrides"]
            lr = (path.parent / "logs" / "quest" / "scalars" / "tokenizer_quest" / "lr.csv").read_text().split()
            from torchrl_oat.training import TrainConfig

            end = 1e-3 * TrainConfig().min_lr_ratio  # where the schedule ends, from the lr given
            assert float(lr[-1].split(",")[-1]) == pytest.approx(end)
        files.append(path)
    return files


def test_train_tokenizer_refuses_an_executed_part_longer_than_the_chunk(tmp_path):
    flags = ("--demos", str(tmp_path / "none"), "--out", str(tmp_path / "t.pt"), "--horizon", "16", "--num-exec", "17")
    assert "--num-exec must lie in [1, --horizon 16], got 17" in refusal("train_tokenizer", *flags)


def test_train_tokenizer_refuses_an_unknown_training_field(tmp_path):
    flags = ("--demos", str(tmp_path / "none"), "--out", str(tmp_path / "t.pt"), "--train-fields", "lrr=1e-3")
    assert "--train-fields" in (said := refusal("train_tokenizer", *flags)) and "lrr" in said


def test_train_tokenizer_refuses_a_batch_size_below_one(tmp_path):
    flags = ("--demos", str(tmp_path / "none"), "--out", str(tmp_path / "t.pt"), "--batch-size", "0")
    assert "--batch-size must be >= 1, got 0" in refusal("train_tokenizer", *flags)


def test_train_tokenizer_recipe_writes_loadable_files_and_logs(tokenizer_files):
    from torchrl_oat.tokenizers import load_tokenizer

    kinds = [load_tokenizer(p).kind for p in tokenizer_files]
    assert kinds == ["oat", "oatx", "quest", "faster", "bin", "fast"]
    scalars = tokenizer_files[0].parent / "logs" / "oat" / "scalars" / "tokenizer_oat"
    assert (scalars / "mse.csv").exists() and (scalars / "lr.csv").exists()


def test_train_tokenizer_resume(mw_demos_dir, tmp_path):
    path = tmp_path / "oat.pt"
    flags = ("--tokenizer", "oat", "--demos", str(mw_demos_dir), "--out", str(path), "--quick")
    here("train_tokenizer", *flags)
    ckpt = path.with_name(path.name + ".ckpt")
    assert ckpt.exists()
    here("train_tokenizer", *flags, "--resume")


def test_benchmark_tokenizers_recipe(mw_demos_dir, tokenizer_files, tmp_path):
    out = tmp_path / "bench.json"
    printed = cli("recipes/benchmark_tokenizers.py", "--demos", str(mw_demos_dir), "--tokenizers",
                  *map(str, tokenizer_files), "--out", str(out), "--samples", "200", "--speed-seconds", "0.05",
                  "--train-steps", "1")
    assert "| oat |" in printed and "| fast |" in printed
    results = json.loads(out.read_text())
    assert set(results["oat"]["mse_by_prefix"]) == {"1", "2", "4", "8"}
    assert set(results["bin"]["mse_by_prefix"]) == {"full"} and results["bin"]["tokens_per_chunk"] == 128
    for name in ("oat", "oatx", "quest", "faster", "bin"):
        assert results[name]["decodable_rate"] == 1.0
    assert set(results["faster"]["mse_by_prefix"]) == {"4", "8"}, "MetaWorld patches: 2 groups x 2 x 2 levels"
    assert 0.0 <= results["fast"]["decodable_rate"] < 1.0
    assert "train_chunks_per_s_bf16" in results["oat"] and "train_chunks_per_s_fp32" in results["quest"]
    assert (tmp_path / "bench_mse_by_prefix.png").exists() and (tmp_path / "bench_prefix_lab.png").exists()


@pytest.fixture(scope="module")
def bc_quick_run(tmp_path_factory):
    """A ``bc_oat.py --quick`` run directory and its printed output."""
    tmp = tmp_path_factory.mktemp("bc")
    stdout = run("recipes/bc_oat.py", "--quick", "--out", str(tmp / "run"), "--demos-dir", str(tmp / "demos"))
    return tmp / "run", stdout


def test_bc_oat_quick(bc_quick_run):
    out, stdout = bc_quick_run
    results = json.loads((out / "results.json").read_text())
    assert set(results["success_by_prefix"]) == {"1", "2", "4", "8"}
    assert set(results["latency_ms_by_prefix"]) == {"1", "2", "4", "8"}
    for k, success in results["success_by_prefix"].items():
        assert 0.0 <= success <= 1.0
        assert set(results["success_by_prefix_by_task"][k]) == set(results["expert_success"])
        assert results["latency_ms_by_prefix"][k] > 0
    assert results["tokens_per_chunk"] == 8 and results["wall_s"] > 0 and results["eval_env_steps"] > 0
    assert results["config"]["tokenizer"] == "oat" and "torch" in results["versions"]
    assert set(results["tokenizer"]["val_mse_by_prefix"]) == {"1", "2", "4", "8"}
    assert set(results["tokenizer"]["val_executed_mse_by_prefix"]) == {"1", "2", "4", "8"}
    assert "on the 16 executed actions: k=1:" in stdout
    for k, err in results["open_loop_by_prefix"].items():  # the validation windows, without the simulator
        assert len(err["id_agreement"]) == int(k) and err["executed_mse"] > 0 and err["code_executed_mse"] > 0
    assert set(results["open_loop_by_prefix"]) == {"1", "2", "4", "8"}
    for name in ("tokenizer.pt", "policy.pt", "agent.pt", "success_latency.png", "results.md", "eval/k8.json"):
        assert (out / name).exists(), name
    assert "| k | success |" in stdout
    # every stage's output exists: a rerun skips them all and reports the same evaluation
    again = here("bc_oat", "--quick", "--out", str(out), "--demos-dir", str(out.parent / "demos"))
    assert "| k | success |" in again
    assert json.loads((out / "results.json").read_text())["success_by_prefix"] == results["success_by_prefix"]
    # another decoding of the same run reports beside the default one, not over it
    here("bc_oat", "--quick", "--out", str(out), "--demos-dir", str(out.parent / "demos"), "--prefixes", "8",
         "--greedy-after", "1")
    other = json.loads((out / "results-greedy-after1.json").read_text())
    assert set(other["success_by_prefix"]) == {"8"} and other["config"]["greedy_after"] == 1
    assert json.loads((out / "results.json").read_text())["success_by_prefix"] == results["success_by_prefix"]
    assert (out / "eval" / "k8-greedy-after1.json").exists() and (out / "results-greedy-after1.md").exists()
    # so does another execution of the same decisions, and the agent file stays as trained
    here("bc_oat", "--quick", "--out", str(out), "--demos-dir", str(out.parent / "demos"), "--prefixes", "8",
         "--num-exec", "8")
    shorter = json.loads((out / "results-exec8.json").read_text())
    assert set(shorter["success_by_prefix"]) == {"8"} and shorter["config"]["num_exec"] == 8
    decisions = {name: json.loads((out / "eval" / f"{name}.json").read_text())["decisions"]
                 for name in ("k8", "k8-exec8")}
    assert decisions["k8-exec8"] > decisions["k8"], decisions  # 48-step episodes: 6 decisions each, not 3
    assert json.loads((out / "results.json").read_text())["success_by_prefix"] == results["success_by_prefix"]
    from torchrl_oat.agent import load_agent

    assert load_agent(out).num_exec == 16


def test_bc_oat_trains_the_same_whether_it_generates_or_loads_its_demos(bc_quick_run, tmp_path):
    """The fixture's run generated its demos; a run on the saved demos trains the same tokenizer and policy.

    Equal up to float rounding: the process that ran the simulator computes the last digits differently (the
    quick MSE moves by ~1e-6 relative; 20 Adam steps carry that to a relative weight distance of ~1e-3),
    while another seed moves this MSE by several percent and the policy's weights by their own size (measured
    relative distance 1.05).
    """
    import torch

    first, _ = bc_quick_run
    out = tmp_path / "again"
    here("bc_oat", "--quick", "--out", str(out), "--demos-dir", str(first.parent / "demos"))
    a, b = (json.loads((d / "results.json").read_text()) for d in (first, out))
    assert a["tokenizer"]["val_mse_by_prefix"] == pytest.approx(b["tokenizer"]["val_mse_by_prefix"], rel=1e-4)
    pa, pb = (torch.load(d / "policy.pt", weights_only=False)["state_dict"] for d in (first, out))
    assert pa.keys() == pb.keys()
    distance = sum((pa[k].float() - pb[k].float()).square().sum() for k in pa).sqrt()
    assert distance / sum(pa[k].float().square().sum() for k in pa).sqrt() < 0.02


def test_agent_file_alone_rebuilds_the_recipes_env_and_evaluation(bc_quick_run):
    """The agent file carries what the env needs: evaluating it with only the file's contents reproduces the
    recipe's k = 2 evaluation (same fixed episodes)."""
    from torchrl_oat.agent import TokenAgent, load_agent
    from torchrl_oat.evaluation import evaluate_agent

    out, _ = bc_quick_run
    agent = load_agent(out)  # a run directory works too
    results = json.loads((out / "results.json").read_text())
    assert isinstance(agent, TokenAgent) and agent.tasks == list(results["expert_success"])
    assert agent.num_exec == results["config"]["num_exec"] and agent.meta["seed"] == results["config"]["seed"]
    again = evaluate_agent(agent, prefix=2, episodes_per_task=results["config"]["eval_episodes"],
                           num_envs=agent.meta["num_envs"], seed=agent.meta["seed"], progress=False)
    assert again["success_by_task"] == results["success_by_prefix_by_task"]["2"]


def test_rl_finetune_quick(bc_quick_run, tmp_path):
    run_dir, _ = bc_quick_run
    out = tmp_path / "rl"
    stdout = cli("recipes/rl_finetune.py", "--checkpoint", str(run_dir), "--quick", "--out", str(out))
    results = json.loads((out / "results.json").read_text())
    assert 0 <= results["success_before"] <= 1 and 0 <= results["success_after"] <= 1
    assert set(results["success_after_by_task"]) == set(results["success_before_by_task"])
    assert results["iterations"] == 2 and results["env_steps"] > 0 and results["wall_s"] > 0
    assert results["config"]["algo"] == "grpo" and results["config"]["rl"]["group_size"] == 2
    assert len(results["train_curve"]) == 2 and results["curve"][0]["env_steps"] == 0
    for name in ("policy.pt", "agent.pt", "record.json", "rl.ckpt", "success_curve.png", "results.md",
                 "eval/before.json"):
        assert (out / name).exists(), name
    assert "| before |" in stdout
    # a fine-tuned policy loads; a rerun skips every stage; PPO on a prefix runs too
    again = here("rl_finetune", "--checkpoint", str(run_dir), "--quick", "--out", str(out))
    assert "| after |" in again and json.loads((out / "results.json").read_text())["env_steps"] == results["env_steps"]
    here("rl_finetune", "--checkpoint", str(run_dir), "--quick", "--algo", "ppo", "--num-tokens", "2",
         "--out", str(tmp_path / "ppo"))
    assert json.loads((tmp_path / "ppo" / "results.json").read_text())["config"]["rl"]["num_tokens"] == 2


def test_the_scaling_benchmark_quick(bc_quick_run, tmp_path):
    run_dir, _ = bc_quick_run
    out = tmp_path / "scaling"
    # collection on worker processes; the evaluation on the local engine (test_collectors runs the same fixed
    # episodes on workers), which forks its env processes instead of starting interpreters
    printed = cli("recipes/benchmark_scaling.py", "--agent", str(run_dir), "--quick", "--parts", "collect",
                  "--engines", "multiproc", "--out", str(out))
    collect = json.loads((out / "collect.json").read_text())
    assert [(r["engine"], r["workers"]) for r in collect] == [("multiproc", 2)]
    assert collect[0]["steps_per_s"] > 0 and "| multiproc | 2 |" in printed
    printed = here("benchmark_scaling", "--agent", str(run_dir), "--quick", "--parts", "update", "eval",
                   "--engines", "local", "--out", str(out))
    assert json.loads((out / "update.json").read_text())["updates"] >= 1
    (evaluation,) = json.loads((out / "eval.json").read_text())  # each prefix in turn, as bc_oat evaluates them
    assert list(evaluation["by_prefix"]) == ["1", "8"] and (out / "eval" / "local-4.json").exists()
    assert evaluation["seconds"] == pytest.approx(sum(p["seconds"] for p in evaluation["by_prefix"].values()))
    assert "wall s, k = 1 / 8" in printed


@pytest.mark.parametrize(("flags", "message"), [(["--algo", "sac"], "algo must be one of"),
                                               (["--checkpoint", "/nonexistent"], "No such file"),
                                               (["--device", "tpu"], "not a torch device name"),
                                               (["--token-cost", "0.1"], "pass --adaptive-depth"),
                                               (["--adaptive-depth", "--num-tokens", "2"], "leave --num-tokens unset")])
def test_rl_finetune_rejects_bad_flags(bc_quick_run, tmp_path, flags, message):
    assert message in refusal("rl_finetune", "--checkpoint", str(bc_quick_run[0]), "--out", str(tmp_path), *flags)


def test_bc_oat_quick_continuous_baseline(tmp_path):
    out = tmp_path / "none"
    here("bc_oat", "--quick", "--tokenizer", "none", "--out", str(out), "--demos-dir", str(tmp_path / "d"))
    results = json.loads((out / "results.json").read_text())
    assert list(results["success_by_prefix"]) == ["chunk"] and results["tokens_per_chunk"] is None
    assert set(results["open_loop_by_prefix"]["chunk"]) == {"executed_mse", "chunk_mse", "windows"}


def test_bc_oat_quick_on_robosuite_stack(tmp_path):
    out = tmp_path / "stack"
    cli("recipes/bc_oat.py", "--quick", "--suite", "robosuite", "--tasks", "stack", "--out", str(out),
        "--demos-dir", str(tmp_path / "d"), "--prefixes", "8", "--num-envs", "1")
    results = json.loads((out / "results.json").read_text())
    assert list(results["success_by_prefix_by_task"]["8"]) == ["stack"] and results["expert_success"]["stack"] > 0


def test_bc_oat_quick_on_dm_control(tmp_path):
    out = tmp_path / "dmc"
    cli("recipes/bc_oat.py", "--quick", "--suite", "dm_control", "--tasks", "scripted", "--out", str(out),
        "--demos-dir", str(tmp_path / "d"), "--prefixes", "2", "8")
    results = json.loads((out / "results.json").read_text())
    assert set(results["success_by_prefix_by_task"]["8"]) == {"point_mass-easy", "reacher-easy", "cartpole-balance"}
    assert results["expert_success"]["reacher-easy"] == 1.0


@pytest.mark.parametrize(("flags", "message"), [(["--tokenizer", "vq"], "--tokenizer must be one of"),
                                               (["--device", "tpu"], "not a torch device name"),
                                               (["--objective", "paper"], "--objective must be default or"),
                                               (["--tokenizer", "oatx", "--objective", "reference"],
                                                "applies to --tokenizer oat or faster, not"),
                                               (["--tokenizer", "none", "--block-size", "2"],
                                                "applies to token policies"),
                                               (["--tokenizer-fields", "levels"], "--tokenizer-fields"),
                                               (["--policy-fields", "dropout=0.1,wdith=64"],
                                                "has no config field 'wdith'"),
                                               (["--policy-fields", "temperature=0"], "temperature must be > 0"),
                                               (["--tokenizer", "none", "--policy-fields", "dropout=0.1"],
                                                "--policy-fields applies to token policies"),
                                               (["--tokenizer", "bin", "--code-smoothing", "0.1"],
                                                "--code-smoothing needs FSQ ids"),
                                               (["--code-smoothing", "2"], "must lie in [0, 1]"),
                                               (["--tokenizer", "none", "--greedy-after", "1"],
                                                "--greedy-after takes a count of ids >= 0, for a token policy"),
                                               (["--greedy", "--greedy-after", "1"], "not with --tokenizer none or"),
                                               (["--greedy-after", "-1"], "--greedy-after takes a count"),
                                               (["--num-exec", "33"], "--num-exec must lie in [1, 32]")])
def test_bc_oat_rejects_bad_flags(tmp_path, flags, message):
    assert message in refusal("bc_oat", *flags, "--out", str(tmp_path))
    assert not any(tmp_path.iterdir()), "a refused run writes nothing"


def test_bc_oat_refuses_in_a_subprocess_too(tmp_path):
    proc = subprocess.run([sys.executable, "recipes/bc_oat.py", "--tokenizer", "vq", "--out", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "--tokenizer must be one of" in proc.stderr and "Traceback" not in proc.stderr


def test_benchmark_oat_budget_recipe(mw_demos_dir, tmp_path):
    out = tmp_path / "budget.json"
    cli("recipes/benchmark_oat_budget.py", "--demos", str(mw_demos_dir), "--budget", "0.01", "--eval-every", "12",
        "--out", str(out))
    from torchrl_oat.tokenizer_training import TRAIN_DEFAULTS

    steps = int(TRAIN_DEFAULTS["oat"]["steps"] * 0.01)  # 1% of the default run, an evaluation every 12 steps
    curve = json.loads(out.read_text())["curve"]
    assert [c["step"] for c in curve] == list(range(12, steps + 1, 12)) and len(curve) >= 2
    assert curve[0]["train_seconds"] < curve[1]["train_seconds"]
    assert set(curve[-1]["mse_by_prefix"]) == {"1", "2", "4", "8"} and out.with_suffix(".png").exists()


def test_benchmark_latency_recipe(tmp_path):
    out = tmp_path / "latency.json"
    # --compiled with no block size: compiling the default-size models takes minutes (test_compiled covers it)
    stdout = cli("recipes/benchmark_latency.py", "--rounds", "1", "--repeats", "2", "--batches", "1", "2",
                 "--compiled", "--out", str(out))
    results = json.loads(out.read_text())
    assert set(results["latency_ms"]) == {"batch1", "batch2"}
    names = {"oat1", "oat2", "oat4", "oat8", "oat8-b2", "oat8-b4", "oat8-b8", "faster8", "faster8-b4", "bin"}
    assert all(set(r) == names for r in results["latency_ms"].values())
    assert all(ms > 0 for r in results["latency_ms"].values() for ms in r.values())
    assert results["tokens"] == {"oat": 8, "faster": 8, "bin": 128}
    assert "Bin / OAT8" in stdout and "OAT8 / BAR" in stdout


def test_benchmark_precision_recipe(tmp_path):
    import torch

    from torchrl_oat.device import native_bf16

    out = tmp_path / "precision.json"
    stdout = cli("recipes/benchmark_precision.py", "--quick", "--kinds", "oat", "--out", str(out))
    results = json.loads(out.read_text())
    assert results["native_bf16"] is native_bf16(torch.device("cpu")) is results["machine"]["native_bf16"]
    if Path("/proc/cpuinfo").exists():  # Linux: the generation behind a shared model name
        assert results["machine"]["cpu_family"].isdigit() and results["machine"]["cpu_model"].isdigit()
    assert all(v > 0 for v in results["train_chunks_per_s"]["oat"].values()) and results["matmul_ms"]["bf16"] > 0
    assert f"training default {'bf16' if results['native_bf16'] else 'fp32'}" in stdout


def test_benchmark_oat_objectives_recipe(tmp_path):
    from torchrl_oat.tokenizers import load_tokenizer

    out = tmp_path / "bench"
    flags = ["--quick", "--seeds", "0", "1", "--demos-seed", "0", "--tasks", "coffee-pull",
             "--demos-root", str(tmp_path / "demos"), "--out", str(out),
             "--variants", "reference", "default", "f1:nested_loss=full+one,lr=1e-3,batch_size=16", "x:kind=oatx",
             "fa:kind=faster,dim_groups=((0,1,2),(3,))"]
    printed = cli("recipes/benchmark_oat_objectives.py", *flags)
    summary = json.loads((out / "results.json").read_text())
    rows = {r["variant"]: r for r in summary["rows"]}
    assert list(rows) == ["reference", "default", "f1", "x", "fa"] and all(r["seeds"] == [0, 1] for r in rows.values())
    assert set(rows["f1"]["mse"]) == {"1", "2", "4", "8"} and rows["f1"]["full_max_over_min"] >= 1.0
    assert set(rows["fa"]["mse"]) == {"4", "8"}, "FASTER reports its whole levels"
    runs = {(r["variant"], r["seed"]): r for r in summary["runs"]}
    assert runs["f1", 0]["model"]["nested_loss"] == "full+one" and runs["f1", 0]["train"]["lr"] == 1e-3
    assert runs["f1", 0]["train"]["batch_size"] == 16 and "batch_size" not in runs["f1", 0]["model"]
    assert runs["x", 1]["kind"] == "oatx" and len(runs["x", 1]["position_entropy"]) == 8
    demo_dirs = [p.name for p in (tmp_path / "demos").iterdir() if p.is_dir()]  # (beside each, its .lock file)
    assert {r["demos_seed"] for r in summary["runs"]} == {0} and demo_dirs == ["metaworld-coffee-pull-2-seed0"], (
        "both seeds train on seed 0's demos")
    assert runs["x", 0]["val_mse_by_prefix"] != runs["x", 1]["val_mse_by_prefix"], "the seeds still differ"
    assert load_tokenizer(out / "f1-seed1-demos0.pt").config["nested_loss"] == "full+one"
    assert summary["machine"]["cpu"] and "| f1 | 2 |" in printed and (out / "results.md").exists()
    # every (variant, seed) is kept: a rerun trains nothing and gives the same table
    again = here("benchmark_oat_objectives", *flags)
    assert json.loads((out / "results.json").read_text())["runs"] == summary["runs"] and "| f1 | 2 |" in again


def test_benchmark_oat_objectives_rejects_bad_variants(tmp_path):
    assert "is not field=value" in refusal("benchmark_oat_objectives", "--variants", "a:lr", "--out", str(tmp_path))


def test_benchmark_bc_quick_end_to_end(bc_quick_run, tmp_path):
    """oat (the quick bc_oat run, which the benchmark finds finished), none and none@wall on one seed; a second
    seed's runs (copies, to keep the test short) join the aggregate: a row per (method, k), every interval holds
    its mean, the wall-matched baseline got OAT's training seconds in steps, and a rerun trains nothing."""
    out, docs, demos = tmp_path / "bench", tmp_path / "docs" / "mt4", str(tmp_path / "demos")
    common = ("recipes/benchmark_bc.py", "--quick", "--tokenizers", "none@wall", "--out", str(out),
              "--demos-root", demos)
    shutil.copytree(bc_quick_run[0], out / "oat-seed0")  # bc_oat --quick, seed 0: the run the benchmark makes
    printed = cli(*common, "--seeds", "0")
    assert "== oat seed 0: done" in printed and "== none seed 0:" in printed
    oat, plain, wall = (json.loads((out / f"{m}-seed0" / "results.json").read_text())
                        for m in ("oat", "none", "none-wall"))
    per_step = plain["train_seconds"]["policy"] / plain["policy_steps"]
    assert wall["policy_steps"] == max(1, round(sum(oat["train_seconds"].values()) / per_step))
    for method in ("oat", "none", "none-wall"):
        results = json.loads((out / f"{method}-seed0" / "results.json").read_text())
        results["config"]["seed"] = 1
        (out / f"{method}-seed1").mkdir()
        (out / f"{method}-seed1" / "results.json").write_text(json.dumps(results))
    printed = here("benchmark_bc", *common[1:], "--seeds", "0", "1", "--docs", str(docs))
    assert "bc_oat.py --tokenizer" not in printed, "finished runs are skipped"
    summary = json.loads((docs.with_suffix(".json")).read_text())
    table = summary["table"]
    assert list(table) == ["oat", "none", "none@wall"] and summary["machine"]["cpu"]
    assert set(table["oat"]["by_k"]) == {"1", "2", "4", "8"} and list(table["none"]["by_k"]) == ["chunk"]
    for entry in table.values():
        assert entry["seeds"] == [0, 1]
        for row in entry["by_k"].values():
            s = row["success"]
            assert s["low"] <= s["mean"] <= s["high"] and s["seeds"] == 2 and s["episodes"] == 8
    assert table["oat"]["by_k"]["8"]["val_mse"]["n"] == 2 and table["none"]["by_k"]["chunk"]["val_mse"] is None
    assert table["oat"]["by_k"]["8"]["open_loop_mse"]["n"] == 2 and table["none"]["by_k"]["chunk"]["open_loop_mse"]
    assert "| none@wall | chunk |" in printed and docs.with_suffix(".png").exists() and (out / "results.md").exists()
    paired = summary["paired"]  # the first method's largest k against each other method, paired by seed
    assert list(paired) == ["oat k=8 - none k=chunk", "oat k=8 - none@wall k=chunk"]
    for d in paired.values():
        assert d["seed_ids"] == [0, 1] and d["low"] <= d["mean"] <= d["high"] and len(d["per_seed"]) == 2
    assert "- oat k=8 - none k=chunk: " in printed
    partial = here("benchmark_bc", "--quick", "--aggregate-only", "--tokenizers", "oat", "oatx", "--seeds",
                  "0", "1", "2", "--out", str(out), "--demos-root", demos)
    summary = json.loads((out / "results.json").read_text())  # runs nothing; oatx has no finished run
    assert list(summary["table"]) == ["oat"] and summary["table"]["oat"]["seeds"] == [0, 1] and "== " not in partial
    # another execution of the same decisions: the trained run is evaluated again, beside its default results
    shorter = here("benchmark_bc", "--quick", "--tokenizers", "none", "--seeds", "0", "--num-exec", "8", "--out",
                   str(out), "--demos-root", demos)
    assert "--num-exec 8" in shorter and "8 of 32 actions executed per decision" in shorter
    assert json.loads((out / "results.json").read_text())["num_exec"] == 8
    exec8, default = (json.loads((out / "none-seed0" / name).read_text()) for name in ("results-exec8.json",
                                                                                       "results.json"))
    assert exec8["config"]["num_exec"] == 8 and default["config"]["num_exec"] == 16
    assert exec8["train_seconds"] == default["train_seconds"], "nothing trained again"


def test_benchmark_bc_rejects_unknown_methods(tmp_path):
    assert "unknown --tokenizers ['vq']" in refusal("benchmark_bc", "--tokenizers", "oat", "vq", "--out", str(tmp_path))
    assert "the benchmark evaluates with the paper's decoding" in refusal(
        "benchmark_bc", "--bc-args=--greedy-after 1", "--out", str(tmp_path))
    assert "pass --num-exec to the benchmark itself" in refusal(
        "benchmark_bc", "--bc-args=--num-exec 8", "--out", str(tmp_path))
    assert "--num-exec must lie in [1, 32]" in refusal("benchmark_bc", "--num-exec", "0", "--out", str(tmp_path))


def test_benchmark_bc_block_methods_run_after_their_plain_run(tmp_path):
    benchmark_bc = recipe("benchmark_bc")
    assert benchmark_bc.split_method("oat@b4") == ("oat", 4) and benchmark_bc.split_method("none@wall") == (
        "none@wall", 1)
    assert benchmark_bc.ordered(["oat@b4", "oatx", "oat@b2"]) == ["oat", "oat@b2", "oat@b4", "oatx"]
    for bad in ("oat@4", "oat@b0", "none@b2"):
        with pytest.raises(ValueError, match="KIND@bN"):
            benchmark_bc.split_method(bad)
    assert "KIND@bN" in refusal("benchmark_bc", "--tokenizers", "oat@x", "--out", str(tmp_path))


def test_benchmark_depth_quick(bc_quick_run, tmp_path):
    """Fixed prefixes and both depth rules on the same episodes; the table, the frontier and a resumed rerun."""
    run_dir, _ = bc_quick_run
    out = tmp_path / "depth"
    printed = cli("recipes/benchmark_depth.py", "--quick", "--runs", str(run_dir), "--out", str(out))
    table = json.loads((out / "results.json").read_text())
    assert set(table["configs"]) == {"k1", "k2", "k4", "k8", "confidence0.9", "uncertain0.5", "drawn-confidence0.9",
                                     "drawn-uncertain0.5", "refinement0.2"}
    assert table["configs"]["k8"]["latency_share"] == 1.0 and table["configs"]["k2"]["mean_tokens"] == 2
    for row in table["configs"].values():
        assert 0 <= row["success"]["mean"] <= 1 and row["latency_ms"] > 0 and 1 <= row["mean_tokens"] <= 8
    assert (out / "frontier.png").exists() and (out / "depth_by_task.png").exists() and "| k8 |" in printed
    again = here("benchmark_depth", "--quick", "--runs", str(run_dir), "--out", str(out))
    assert "confidence0.9: success" not in again, "every evaluation was cached"


def test_benchmark_depth_reads_the_runs_own_fixed_prefix_evaluations(tmp_path):
    """A fixed k that bc_oat evaluated on the benchmark's episodes, its ids sampled from the same seed, is read,
    not evaluated again; any other evaluation setting (episodes, greedy, a step cap, a quick run, another
    sampling seed or none recorded) is not taken for it."""
    depth = recipe("benchmark_depth")
    run_dir = tmp_path / "run"
    (run_dir / "eval").mkdir(parents=True)
    own = {"success": 0.25, "sampling_seed": depth.EVAL_SEED + 3, "collector": "local", "sampler": depth.SAMPLER}
    config = {"eval_episodes": 50, "greedy": False, "max_steps": None, "quick": False}
    args = depth.Args(runs=[str(run_dir)])
    for differs, expected in (({}, own), ({"eval_episodes": 20}, None), ({"greedy": True}, None),
                              ({"max_steps": 100}, None), ({"quick": True}, None)):
        (run_dir / "eval" / "k2.json").write_text(json.dumps(own))
        (run_dir / "results.json").write_text(json.dumps({"config": config | differs}))
        assert depth.run_evaluation(args, str(run_dir), 2, seed=3) == expected, differs
    assert depth.run_evaluation(args, str(run_dir), 2, seed=4) is None, "sampled from another seed"
    (run_dir / "eval" / "k2.json").write_text(json.dumps(own | {"collector": "multiproc"}))
    assert depth.run_evaluation(args, str(run_dir), 2, seed=3) is None, "sampled on workers"
    (run_dir / "eval" / "k2.json").write_text(json.dumps({"success": 0.25}))
    assert depth.run_evaluation(args, str(run_dir), 2, seed=3) is None, "written before sampling was seeded"
    (run_dir / "eval" / "k2.json").write_text(json.dumps(own | {"sampler": "multinomial"}))
    assert depth.run_evaluation(args, str(run_dir), 2, seed=3) is None, "drawn by another sampler"
    assert depth.run_evaluation(args, str(run_dir), 4, seed=3) is None, "k = 4 was not evaluated"
    assert depth.run_evaluation(args, str(run_dir / "agent.pt"), 2, seed=3) is None, "an agent file has none"


def test_benchmark_depth_prices_each_configuration_at_the_ids_it_chose_in_its_evaluation():
    depth = recipe("benchmark_depth")
    run = {"latency_by_depth": {"k1": {"1": 10.0}, "k8": {"8": 30.0}, "rule": {"1": 11.0, "8": 33.0}},
           "evaluations": {"rule": {"tokens_by_task": {"a": {"1": 3, "8": 1}, "b": {"4": 1}}}}}
    ms, untimed = depth.evaluated_latency(run, "rule")  # k = 4 never timed, no fixed k4: the nearest timed k (1)
    assert ms == pytest.approx((3 * 11 + 33 + 11) / 5) and untimed == pytest.approx(0.2)
    run["latency_by_depth"]["k4"] = {"4": 20.0}
    assert depth.evaluated_latency(run, "rule")[0] == pytest.approx((3 * 11 + 33 + 20) / 5)
    run["evaluations"]["rule"]["tokens_by_task"] = {}
    with pytest.raises(ValueError, match="rule: its evaluation recorded no decisions"):
        depth.evaluated_latency(run, "rule")


def test_rl_finetune_learns_depth_and_benchmark_depth_adds_it(bc_quick_run, tmp_path):
    """--adaptive-depth: a stop head on the BC policy, trained under a token cost; the tuned agent reloads with
    it and is one more point of the depth benchmark (evaluated and timed on top of the cached ones)."""
    from torchrl_oat.agent import load_agent

    run_dir, _ = bc_quick_run
    out = tmp_path / "learned"
    here("rl_finetune", "--checkpoint", str(run_dir), "--quick", "--adaptive-depth", "--token-cost", "0.5",
         "--stop-init", "0.3", "--out", str(out))
    results = json.loads((out / "results.json").read_text())
    assert results["mean_ids_before"] == 8 and 1 <= results["mean_ids_after"] <= 8
    assert results["config"]["rl"]["token_cost"] == 0.5 and all(1 <= c["ids"] <= 8 for c in results["train_curve"])
    assert "ids / decision" in (out / "results.md").read_text()
    tuned = load_agent(out / "agent.pt")
    assert tuned.policy.stop_lengths == (1, 2, 4) and tuned.policy.stop_head is not None
    depth = tmp_path / "depth"
    none = ("--confidence", "--uncertain", "--drawn-confidence", "--drawn-uncertain", "--refinement")
    here("benchmark_depth", "--quick", "--runs", str(run_dir), "--prefixes", "8", *none, "--out", str(depth))
    printed = here("benchmark_depth", "--quick", "--runs", str(run_dir), "--prefixes", "8", *none,
                   "--learned", str(out / "agent.pt"), "--out", str(depth))
    table = json.loads((depth / "results.json").read_text())
    assert set(table["configs"]) == {"k8", "learned"} and "learned: success" in printed
    assert table["configs"]["learned"]["latency_ms"] > 0 and 1 <= table["configs"]["learned"]["mean_tokens"] <= 8


def test_export_import_then_train_on_imported_demos(tmp_path):
    from torchrl_oat.agent import load_agent

    here("generate_demos", "--suite", "dm_control", "--tasks", "point_mass-easy", "--episodes", "2",
         "--out", str(tmp_path / "gen"), "--export", "robomimic")
    printed = cli("recipes/import_demos.py", "--in", str(tmp_path / "gen.hdf5"), "--out", str(tmp_path / "imported"))
    assert "of dm_control point_mass-easy" in printed
    here("bc_oat", "--quick", "--suite", "dm_control", "--tasks", "point_mass-easy", "--out",
         str(tmp_path / "run"), "--demos-dir", str(tmp_path / "imported"), "--prefixes", "8",
         "--policy-fields", "dropout=0.1,top_k=5", "--code-smoothing", "0.2")
    assert (tmp_path / "run" / "results.json").exists()
    policy = load_agent(tmp_path / "run").policy
    assert (policy.config["dropout"], policy.top_k) == (0.1, 5), "--policy-fields reach the trained policy"
    assert "import_demos:" in refusal("import_demos", "--in", str(tmp_path / "gen"), "--out", str(tmp_path / "x"))


def test_benchmark_bc_reads_a_whole_sequence_tokenizers_mse_for_its_one_row():
    val_mse = recipe("benchmark_bc")._val_mse
    quest = {"tokenizer": {"val_mse_by_prefix": {"full": 0.03}}, "success_by_prefix": {"8": 0.3}}
    oat = {"tokenizer": {"val_mse_by_prefix": {"1": 0.1, "8": 0.006}}, "success_by_prefix": {"1": 0.1, "8": 0.5}}
    assert val_mse(quest, "8") == 0.03 and val_mse(oat, "8") == 0.006 and val_mse(oat, "4") is None
    assert val_mse({"tokenizer": {}, "success_by_prefix": {"chunk": 0.5}}, "chunk") is None  # the regressor
