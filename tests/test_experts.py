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


@pytest.mark.parametrize("task", ["lift", "can", "square"])
def test_robosuite_waypoint_expert_succeeds(task):
    assert _success_rate("robosuite", task, 2, 400) >= 0.5


def test_no_expert_for_stack():
    with pytest.raises(ValueError, match="experts exist for lift, can, square"):
        make_expert(make_env("robosuite", "stack"))
