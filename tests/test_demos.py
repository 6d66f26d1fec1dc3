import json
import shutil

import pytest
import torch

from torchrl_oat.demos import check_finite, generate_demos, load_demos


def test_demo_format(mw_demos):
    data, meta = mw_demos.data, mw_demos.meta
    for key in ["observation", "action", ("next", "reward"), ("next", "done"), "episode", "task_id", "reset_seed"]:
        assert key in data.keys(include_nested=True), key
    assert meta["episodes_kept"] == {"coffee-pull-v3": 4, "box-close-v3": 4}
    assert mw_demos.num_episodes == 8 and len(mw_demos) == meta["num_transitions"]
    assert set(meta) >= {"suite", "tasks", "seed", "episode_seeds", "expert_success", "env_steps", "versions"}
    # each episode: contiguous, one reset seed, ends done, ids run 0..E-1 in order
    ep = data["episode"]
    assert torch.equal(ep, torch.sort(ep).values)
    for e in range(8):
        rows = data[ep == e]
        assert rows["reset_seed"].unique().numel() == 1
        assert rows["next", "done"][-1].item() and not rows["next", "done"][:-1].any()
        assert rows["next", "success"][-5:].all(), "kept demos held success for 5 steps"
    assert meta["episode_seeds"]["coffee-pull-v3"] == data["reset_seed"][data["step"] == 0][:4].tolist()


def test_round_trip_is_exact(mw_demos_dir, mw_demos):
    again = load_demos(mw_demos_dir)
    assert (again.data == mw_demos.data).all()
    assert again.meta == mw_demos.meta


def test_same_command_gives_identical_data(tmp_path, mw_demos):
    again = generate_demos("metaworld", "coffee-pull,box-close", episodes=4, out=tmp_path / "d", seed=0,
                           progress=False)
    assert (again.data == mw_demos.data).all()


def test_demo_initial_state_is_restorable(mw_demos):
    from tensordict import TensorDict

    from torchrl_oat.envs import make_env

    first = mw_demos.data[0]
    env = make_env("metaworld", "coffee-pull", tasks=mw_demos.tasks, seed=123)
    td = env.reset(TensorDict({"reset_seed": first["reset_seed"]}))
    assert torch.equal(td["observation"], first["observation"])


def test_existing_output_is_not_overwritten(mw_demos_dir):
    with pytest.raises(FileExistsError, match="overwrite"):
        generate_demos("metaworld", "coffee-pull", episodes=1, out=mw_demos_dir, progress=False)


def test_interrupted_run_never_loads_and_resumes(tmp_path, monkeypatch):
    import torchrl_oat.demos as demos_mod

    out = tmp_path / "demos"
    real = demos_mod._rollout_task
    calls = []

    def dies_on_second_task(suite, task, *args, **kwargs):
        if calls:
            raise KeyboardInterrupt
        calls.append(task)
        return real(suite, task, *args, **kwargs)

    monkeypatch.setattr(demos_mod, "_rollout_task", dies_on_second_task)
    with pytest.raises(KeyboardInterrupt):
        generate_demos("metaworld", "coffee-pull,box-close", episodes=2, out=out, progress=False)
    assert not out.exists()
    with pytest.raises(ValueError, match="interrupted run"):
        load_demos(tmp_path / "demos.partial")

    resumed = []
    monkeypatch.setattr(demos_mod, "_rollout_task", lambda suite, task, *a, **k: resumed.append(task) or real(
        suite, task, *a, **k))
    demos = generate_demos("metaworld", "coffee-pull,box-close", episodes=2, out=out, progress=False)
    assert resumed == ["box-close-v3"], "the finished task is not rolled out again"
    assert demos.meta["episodes_kept"] == {"coffee-pull-v3": 2, "box-close-v3": 2}
    fresh = generate_demos("metaworld", "coffee-pull,box-close", episodes=2, out=tmp_path / "fresh", progress=False)
    assert (fresh.data == demos.data).all()


def test_nan_demos_are_refused(tmp_path, mw_demos_dir):
    with pytest.raises(ValueError, match=r"episode 3 \(reset seed 7\): entry 'action' contains NaN"):
        td = load_demos(mw_demos_dir).data[:5].clone()
        td["action"][2, 0] = float("nan")
        check_finite(td, "coffee-pull demo episode 3 (reset seed 7)")
    # a corrupted directory on disk is refused on load
    bad = tmp_path / "bad"
    shutil.copytree(mw_demos_dir, bad)
    action_file = next(bad.glob("buffer/storage/action.memmap"))
    raw = bytearray(action_file.read_bytes())
    raw[:4] = bytes.fromhex("0000c07f")  # float32 NaN
    action_file.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="'action' contains NaN"):
        load_demos(bad)


def test_task_whose_expert_keeps_nothing_is_refused(tmp_path):
    with pytest.raises(ValueError, match="the stick-pull-v3 expert kept no episode"):
        generate_demos("metaworld", "stick-pull", episodes=1, out=tmp_path / "d", max_steps=3, progress=False)


def test_foreign_directories_are_refused(tmp_path):
    with pytest.raises(ValueError, match="not a demo directory"):
        load_demos(tmp_path)
    (tmp_path / "meta.json").write_text(json.dumps({"format_version": 99}))
    with pytest.raises(ValueError, match="demo format 99"):
        load_demos(tmp_path)


@pytest.mark.parametrize(("suite", "tasks", "message"), [
    ("dm_control", "point_mass-easy,cheetah-run",
     "no scripted expert for dm_control task cheetah-run; experts exist for point_mass-easy, reacher-easy, cartpole-b"),
    ("dm_control", "walker-walk,cheetah-run", "no scripted expert for dm_control tasks walker-walk, cheetah-run"),
])
def test_tasks_without_an_expert_are_refused_by_name_before_anything_is_written(tmp_path, suite, tasks, message):
    with pytest.raises(ValueError, match=message):
        generate_demos(suite, tasks, episodes=1, out=tmp_path / "d", progress=False)
    assert not list(tmp_path.iterdir())


def test_runs_sharing_a_demo_directory_generate_it_once(tmp_path, monkeypatch):
    import threading
    import time

    from torchrl_oat import demos as demos_module

    calls = []

    def slow_generate(suite, tasks, *, episodes, out, **options):  # stands in for the expert rollouts
        calls.append(out)
        time.sleep(0.3)  # long enough for the other run to find no demos and wait on the lock
        (out / "meta.json").parent.mkdir(parents=True)
        (out / "meta.json").write_text("{}")
        return "generated"

    monkeypatch.setattr(demos_module, "generate_demos", slow_generate)
    monkeypatch.setattr(demos_module, "load_demos", lambda path: "loaded")
    got = []
    runs = [threading.Thread(target=lambda: got.append(demos_module.ensure_demos(
        "metaworld", "coffee-pull", episodes=1, out=tmp_path / "d"))) for _ in range(2)]
    for run in runs:
        run.start()
    for run in runs:
        run.join()
    assert len(calls) == 1 and sorted(got) == ["generated", "loaded"]
