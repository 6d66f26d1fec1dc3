"""robomimic HDF5 export and import: round trip, foreign files, malformed files refused by name."""

import json
import re

import h5py
import numpy as np
import pytest
import torch

from torchrl_oat.demos import check_observation_size, generate_demos
from torchrl_oat.robomimic import LOW_DIM_KEYS, export_robomimic, import_robomimic


@pytest.fixture(scope="module")
def dmc_demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("dmc")
    return generate_demos("dm_control", "point_mass-easy,reacher-easy", episodes=2, out=root / "d", progress=False)


def test_export_then_import_gives_back_the_same_buffer(dmc_demos, tmp_path):
    path = export_robomimic(dmc_demos, tmp_path / "demos.hdf5")
    with h5py.File(path) as f:
        assert sorted(f["data"]) == ["demo_0", "demo_1", "demo_2", "demo_3"]
        assert f["data/demo_0/actions"].shape[1] == 2 and f["data"].attrs["total"] == len(dmc_demos)
    back = import_robomimic(path, tmp_path / "imported")
    assert set(back.data.keys(True, True)) == set(dmc_demos.data.keys(True, True))
    assert (back.data == dmc_demos.data).all()
    assert {k: v for k, v in back.meta.items() if k != "source"} == dmc_demos.meta
    with pytest.raises(FileExistsError):
        import_robomimic(path, tmp_path / "imported")


def _foreign_file(path, *, lengths=(20, 15), corrupt=None):
    """A file laid out as robomimic's low-dim datasets are: obs keys, no next_obs, env_args of a robosuite env."""
    rng = np.random.default_rng(0)
    sizes = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {}})
        for i, n in enumerate(lengths):
            g = data.create_group(f"demo_{i}")
            for key, size in sizes.items():
                g.create_dataset(f"obs/{key}", data=rng.normal(size=(n, size)))
            g.create_dataset("actions", data=rng.uniform(-1, 1, size=(n, 7)))
            g.create_dataset("rewards", data=np.r_[np.zeros(n - 1), 1.0])
            g.create_dataset("dones", data=np.r_[np.zeros(n - 1), 1].astype(np.int64))
        if corrupt:
            corrupt(data)
    return path


def test_a_robomimic_low_dim_file_imports(tmp_path):
    path = _foreign_file(tmp_path / "lift.hdf5")
    demos = import_robomimic(path, tmp_path / "d")
    assert demos.meta["suite"] == "robosuite" and demos.tasks == ["lift"] and demos.num_episodes == 2
    assert demos.meta["source"]["obs_keys"] == list(LOW_DIM_KEYS) and demos.meta["expert_success"] == {"lift": None}
    with h5py.File(path) as f:
        first = np.concatenate([f["data/demo_0/obs"][k][()] for k in LOW_DIM_KEYS], 1)
    obs = demos.data["observation"][demos.data["episode"] == 0]
    assert obs.shape == (20, 19) and torch.allclose(obs, torch.as_tensor(first, dtype=torch.float32))
    nxt = demos.data["next", "observation"][demos.data["episode"] == 0]
    assert torch.equal(nxt[:-1], obs[1:]) and torch.equal(nxt[-1], obs[-1])
    assert demos.data["next", "success"].sum() == 2 and (demos.data["reset_seed"] == -1).all()
    check_observation_size(demos, path)  # robomimic's low-dim observation is the env's: its agents can act there
    picked = import_robomimic(path, tmp_path / "d2", obs_keys=["object"])
    assert picked.data["observation"].shape == (35, 10)
    with pytest.raises(ValueError, match="observations have 10 dims, but the robosuite envs of \\['lift'\\] write 19"):
        check_observation_size(picked, tmp_path / "d2")


def _drop_actions(data):
    del data["demo_1/actions"]


def _ragged(data):
    del data["demo_0/rewards"]
    data["demo_0"].create_dataset("rewards", data=np.zeros(19))


def _empty(data):
    del data["demo_0/actions"]
    data["demo_0"].create_dataset("actions", data=np.zeros((0, 7)))


def _nan(data):
    data["demo_1/obs/object"][3, 2] = np.nan


@pytest.mark.parametrize(("corrupt", "message"), [
    (_drop_actions, "demo_1: missing key 'actions'"),
    (_ragged, "demo_0: 'rewards' has 19 steps, 'actions' has 20 (ragged lengths)"),
    (_nan, "demo_1/obs: 'object' contains NaN/inf"),
    (_empty, "demo_0: 'actions' must be a non-empty [T, D], got shape (0, 7)"),
])
def test_malformed_files_are_refused_naming_the_key(tmp_path, corrupt, message):
    path = _foreign_file(tmp_path / "bad.hdf5", corrupt=corrupt)
    with pytest.raises(ValueError, match=re.escape(message)):
        import_robomimic(path, tmp_path / "d")
    assert not (tmp_path / "d").exists()


def test_files_that_are_not_robomimic_are_refused(tmp_path):
    with h5py.File(tmp_path / "x.hdf5", "w") as f:
        f.create_dataset("actions", data=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="missing key 'data'"):
        import_robomimic(tmp_path / "x.hdf5", tmp_path / "d")
    path = _foreign_file(tmp_path / "y.hdf5")
    with pytest.raises(ValueError, match="missing key 'robot0_joint_pos'"):
        import_robomimic(path, tmp_path / "d", obs_keys=["robot0_joint_pos"])
