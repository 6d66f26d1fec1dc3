import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_oat.envs import make_env, resolve_tasks


@pytest.mark.parametrize(
    "suite,task,obs_dim,action_dim",
    [("metaworld", "box-close", 39, 4), ("robosuite", "lift", 19, 7), ("dm_control", "cheetah-run", 17, 6)],
)
def test_check_env_specs_and_dtypes(suite, task, obs_dim, action_dim):
    env = make_env(suite, task, seed=0, max_steps=10)
    check_env_specs(env)
    td = env.rollout(10)
    assert td["observation"].shape == (10, obs_dim) and td["observation"].dtype == torch.float32
    assert td["action"].shape == (10, action_dim) and td["action"].dtype == torch.float32
    assert td["next", "done"][-1].item(), "episode must be truncated at max_steps"


def test_metaworld_success_entry_and_truncation():
    env = make_env("metaworld", "coffee-pull", seed=0, max_steps=7)
    td = env.rollout(100, break_when_any_done=True)
    assert td.shape == (7,)
    assert td["next", "success"].dtype == torch.bool and td["next", "success"].shape == (7, 1)
    assert td["next", "truncated"][-1].item() and not td["next", "terminated"][-1].item()


def test_reset_seed_restores_the_initial_state_and_resets_differ():
    env = make_env("metaworld", "box-close", seed=3)
    first, second = env.reset(), env.reset()
    assert first["reset_seed"] != second["reset_seed"]
    assert not torch.equal(first["observation"], second["observation"]), "a fresh layout at every reset"
    again = env.reset(TensorDict({"reset_seed": first["reset_seed"]}))
    assert torch.equal(again["observation"], first["observation"])
    assert again["reset_seed"] == first["reset_seed"]


def test_same_seed_same_layouts():
    a, b = make_env("metaworld", "box-close", seed=5), make_env("metaworld", "box-close", seed=5)
    for _ in range(3):
        assert torch.equal(a.reset()["observation"], b.reset()["observation"])


def test_robosuite_reset_seed_restores_state():
    env = make_env("robosuite", "square", seed=0)
    first = env.reset()
    env.reset()
    assert torch.equal(env.reset(TensorDict({"reset_seed": first["reset_seed"]}))["observation"], first["observation"])


def test_task_one_hot_over_a_task_set():
    tasks = resolve_tasks("metaworld", "mt4")
    env = make_env("metaworld", "disassemble", tasks="mt4", seed=0)
    td = env.reset()
    assert td["task"].tolist() == [0.0, 0.0, 1.0, 0.0] and td["task_id"].item() == tasks.index("disassemble-v3")


def test_robosuite_task_set_pads_observations():
    env = make_env("robosuite", "lift", tasks="lift,stack", seed=0, max_steps=3)
    check_env_specs(env)
    obs = env.reset()["observation"]
    assert obs.shape == (32,) and torch.all(obs[19:] == 0)


def test_observation_size_is_what_the_envs_write():
    from torchrl_oat.envs import observation_size

    assert observation_size("robosuite", "lift,stack") == make_env("robosuite", "lift", tasks="lift,stack").reset()[
        "observation"].shape[-1] == 32
    assert observation_size("dm_control", "point_mass-easy") == make_env("dm_control", "point_mass-easy").reset()[
        "observation"].shape[-1]
    with pytest.raises(ValueError, match="robosuite"):
        observation_size("robosuite", "cheetah-run")


def test_success_hold_terminates():
    from torchrl_oat.experts import make_expert

    env = make_env("metaworld", "coffee-pull", seed=0, success_hold=3)
    expert = make_expert(env)
    td = env.rollout(200, policy=expert, break_when_any_done=True)
    success = td["next", "success"].squeeze(-1)
    assert td["next", "terminated"][-1].item()
    assert success[-3:].all()


def test_task_sets_and_lists():
    assert resolve_tasks("metaworld", "mt4") == ["box-close-v3", "coffee-pull-v3", "disassemble-v3", "stick-pull-v3"]
    assert resolve_tasks("metaworld", "box-close, stick-pull-v3") == ["box-close-v3", "stick-pull-v3"]
    assert resolve_tasks("robosuite", "robomimic") == ["lift", "can", "square"]
    assert resolve_tasks("robosuite", "PickPlaceCan,Lift") == ["can", "lift"]


@pytest.mark.parametrize(
    "suite,task,match",
    [("mujoco", "x", "valid suites: metaworld, robosuite, dm_control"),
     ("metaworld", "box-open-v9", "valid tasks: assembly-v3"),
     ("robosuite", "wipe", "valid tasks: lift, can, square, stack"),
     ("dm_control", "cheetah-fly", "valid tasks: acrobot-swingup")],
)
def test_unknown_names_list_the_valid_ones(suite, task, match):
    with pytest.raises(ValueError, match=match):
        make_env(suite, task)


def test_bad_arguments():
    with pytest.raises(ValueError, match="at most 500"):
        make_env("metaworld", "box-close", max_steps=501)
    with pytest.raises(ValueError, match="not in its task set"):
        make_env("metaworld", "box-close", tasks="coffee-pull,stick-pull")
    env = make_env("metaworld", "box-close")
    td = env.reset()
    td["action"] = torch.full((4,), float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        env.step(td)


def test_serial_and_parallel_envs():
    def factory():
        return make_env("metaworld", "box-close", seed=0, max_steps=5)

    for batched in (SerialEnv(2, factory), ParallelEnv(2, factory)):
        check_env_specs(batched)
        td = batched.rollout(5)
        assert td.shape == (2, 5)
        batched.close()


def test_reset_seed_reaches_the_env_through_transforms_and_batched_envs():
    from torchrl.envs import StepCounter

    seed = torch.tensor(1234)
    expected = make_env("metaworld", "box-close", seed=0).reset(TensorDict({"reset_seed": seed}))["observation"]
    transformed = make_env("metaworld", "box-close", seed=9).append_transform(StepCounter())
    assert torch.equal(transformed.reset(TensorDict({"reset_seed": seed}))["observation"], expected)
    batched = SerialEnv(2, lambda: make_env("metaworld", "box-close", seed=9))
    td = batched.reset(TensorDict({"reset_seed": torch.stack([seed, seed + 1])}, [2]))
    assert torch.equal(td["observation"][0], expected) and td["reset_seed"].tolist() == [1234, 1235]
    batched.close()


def test_task_cycle_runs_its_envs_episodes_in_turn_inside_a_batched_env():
    from functools import partial

    from torchrl_oat.envs.task_cycle import TaskCycle, task_cycle

    tasks = ["box-close", "coffee-pull"]
    factories = [partial(make_env, "metaworld", t, tasks=tasks, seed=i, max_steps=3) for i, t in enumerate(tasks)]
    cycle = TaskCycle(factories)
    seed = torch.tensor(1234)  # a given reset seed reaches the env whose turn it is
    expected = make_env("metaworld", "coffee-pull", tasks=tasks).reset(TensorDict({"reset_seed": seed}))
    assert int(cycle.reset()["task_id"]) == 0
    assert torch.equal(cycle.reset(TensorDict({"reset_seed": seed}))["observation"], expected["observation"])
    check_env_specs(cycle)
    cycle.close()
    batched = ParallelEnv(2, partial(task_cycle, factories))  # auto-resets go on in turn in each worker
    td = batched.rollout(7, break_when_any_done=False)
    assert td["task_id"].tolist() == [[0, 0, 0, 1, 1, 1, 0]] * 2 and td["reset_seed"][0].equal(td["reset_seed"][1])
    batched.close()
    assert task_cycle(factories[:1]).task == "box-close-v3"  # one env: itself
    with pytest.raises(ValueError, match="specs differ"):  # a task one-hot over another task set
        TaskCycle([factories[0], partial(make_env, "metaworld", "coffee-pull", max_steps=3)])


def test_dm_control_success_is_a_reward_held_for_some_steps():
    from torchrl_oat.envs.dmc import SUCCESS, RewardHold

    hold = RewardHold(0.8, 3)
    assert hold.flags([0.9, 0.9, 0.7, 0.8, 0.85, 1.0, 1.0, 0.1]) == [False] * 5 + [True, True, False]
    assert hold.flags([0.79] * 10) == [False] * 10
    assert SUCCESS["cartpole-balance"].hold == 500
    with pytest.raises(ValueError, match="hold must be >= 1"):
        RewardHold(0.5, 0)


def test_dm_control_env_reports_its_criterion_and_restores_reset_seeds():
    env = make_env("dm_control", "reacher-easy", seed=0, max_steps=30)
    first = env.reset()
    env.reset()
    again = env.reset(TensorDict({"reset_seed": first["reset_seed"]}))
    assert torch.equal(again["observation"], first["observation"])
    # the flags the env reports follow the backend's criterion over the rewards it reports
    rewards, flags, td = [], [], again
    for _ in range(30):
        td = env.step(td.set("action", torch.full((2,), 0.3)))["next"]
        rewards.append(td["reward"].item())
        flags.append(td["success"].item())
    assert flags == env.backend.success.flags(rewards)


def test_dm_control_task_set_pads_observation_and_action():
    env = make_env("dm_control", "cartpole-balance", tasks="scripted", seed=0, max_steps=5)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["observation"].shape == (5, 6) and td["action"].shape == (5, 2)
    assert (td["observation"][:, 5:] == 0).all() and td["task"][0].tolist() == [0.0, 0.0, 1.0]



def test_metaworld_envs_copy_one_compiled_model_per_file_each_their_own():
    """A MetaWorld env built from the process's compiled model is, byte for byte, the env a fresh compile gives
    (even after an earlier env changed its own model); each file is compiled once; the compiler is put back."""
    import os

    import gymnasium as gym
    import mujoco
    import numpy as np

    from torchrl_oat.envs import metaworld as mw

    def saved(model):
        buffer = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
        mujoco.mj_saveModel(model, None, buffer)
        return buffer

    compiler = mujoco.MjModel.__dict__["from_xml_path"]
    first = mw.MetaWorldBackend("coffee-pull-v3").env.unwrapped
    first.model.body_pos[:] += 1.0  # an env moving its own bodies
    second = mw.MetaWorldBackend("coffee-pull-v3").env.unwrapped
    fresh = gym.make("Meta-World/goal_observable", env_name="coffee-pull-v3", seed=0,
                     disable_env_checker=True).unwrapped  # not through the backend: compiled from the file
    assert np.array_equal(saved(second.model), saved(fresh.model))
    assert not np.array_equal(saved(first.model), saved(second.model))
    assert [path for path, _ in mw._COMPILED].count(os.path.realpath(fresh.fullpath)) == 1
    assert mujoco.MjModel.__dict__["from_xml_path"] is compiler
