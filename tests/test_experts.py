import pytest
import torch
from tensordict import TensorDict

from torchrl_oat.envs import episode_seed, make_env
from torchrl_oat.experts import make_expert


def _success_rate(suite, task, episodes, max_steps):
    env = make_env(suite, task, seed=0, max_steps=max_steps, success_hold=5)
    expert = make_expert(env)
    wins = 0
    for j in range(episodes):
        td = env.reset(TensorDict({"reset_seed": torch.tensor(episode_seed(0, 0, j))}))
        expert.reset()
        traj = env.rollout(max_steps, policy=expert, tensordict=td, auto_reset=False, break_when_any_done=True)
        wins += int(traj["next", "terminated"][-1])
    return wins / episodes


@pytest.mark.parametrize("task", ["box-close", "coffee-pull"])
def test_metaworld_expert_succeeds(task):
    assert _success_rate("metaworld", task, 3, 200) >= 2 / 3


@pytest.mark.parametrize("task", ["lift", "can", "square", "stack"])
def test_robosuite_waypoint_expert_succeeds(task):
    assert _success_rate("robosuite", task, 2, 400) >= 0.5


@pytest.mark.parametrize(("task", "max_steps"), [("point_mass-easy", 300), ("reacher-easy", 100),
                                                 ("cartpole-balance", 520), ("cartpole-swingup", 720)])
def test_dm_control_lqr_expert_succeeds(task, max_steps):
    assert _success_rate("dm_control", task, 3, max_steps) == 1.0


def test_dm_control_expert_in_a_task_set_writes_the_padded_action():
    env = make_env("dm_control", "cartpole-balance", tasks="scripted", seed=0)
    expert = make_expert(env)
    action = expert(env.reset())["action"]
    assert action.shape == (2,) and action[1] == 0.0 and action[0] != 0.0


def test_a_task_without_an_expert_is_refused_by_name():
    with pytest.raises(ValueError, match="no dm_control expert for task 'cheetah-run'; experts exist for point_mass"):
        make_expert(make_env("dm_control", "cheetah-run"))
