import pytest
import torch

from torchrl_oat.windows import DemoWindows, make_windows, split_episodes


def test_windows_never_cross_episodes(mw_demos):
    data = mw_demos.data
    w = make_windows(data, obs_horizon=3, horizon=32)
    assert w["observation_history"].shape == (len(data), 3, 39)
    assert w["vla_action", "chunk"].shape == (len(data), 32, 4) and w["action_is_pad"].shape == (len(data), 32)
    ep, step = data["episode"], data["step"]
    for i in torch.randperm(len(data))[:200].tolist():
        rows = (ep == ep[i]).nonzero().squeeze(-1)
        start, end = rows[0].item(), rows[-1].item()
        t = i - start
        # chunk: the episode's own future actions, then its last action repeated, flagged as padding
        n_real = min(32, end - i + 1)
        assert torch.equal(w["vla_action", "chunk"][i, :n_real], data["action"][i : i + n_real])
        assert torch.equal(w["vla_action", "chunk"][i, n_real:], data["action"][end].expand(32 - n_real, 4))
        assert w["action_is_pad"][i].tolist() == [False] * n_real + [True] * (32 - n_real)
        # history: the last 3 observations of the same episode, the first one repeated at its start
        hist = [data["observation"][start + max(t - k, 0)] for k in (2, 1, 0)]
        assert torch.equal(w["observation_history"][i], torch.stack(hist))
        assert step[i] == t


def test_split_is_by_episode_per_task_and_seeded(mw_demos):
    train, val = split_episodes(mw_demos.data, val_fraction=0.25, seed=0)
    assert set(train).isdisjoint(val) and sorted(train + val) == list(range(8))
    per_task = mw_demos.data["task_id"][mw_demos.data["step"] == 0]
    assert sorted(per_task[val].tolist()) == [0, 1], "each task has one validation episode"
    assert split_episodes(mw_demos.data, val_fraction=0.25, seed=0) == (train, val)
    with pytest.raises(ValueError, match="val_fraction"):
        split_episodes(mw_demos.data, val_fraction=1.0)


def test_demo_windows_buffer_batches(mw_demos):
    windows = DemoWindows(mw_demos, val_fraction=0.25)
    assert set(windows.train["episode"].tolist()) == set(windows.train_episodes)
    assert set(windows.val["episode"].tolist()) == set(windows.val_episodes)
    batch = windows.buffer("train", batch_size=16).sample()
    assert batch["observation_history"].shape == (16, 2, 39) and batch["vla_action", "chunk"].shape == (16, 32, 4)
    assert batch["task"].shape == (16, 2) and batch["task_id"].shape == (16,)
    assert torch.isin(batch["episode"], torch.tensor(windows.train_episodes)).all()
    with pytest.raises(ValueError, match="split must be"):
        windows.buffer("test")


def test_task_balanced_batches_weigh_every_task_the_same(mw_demos):
    windows = DemoWindows(mw_demos, val_fraction=0.25, balance_tasks=True)
    counts = torch.bincount(windows.train["task_id"])
    # make task 0 dominate the stored rows: 10 copies of its windows
    windows.train = torch.cat([windows.train[windows.train["task_id"] == 0]] * 10 + [windows.train])
    torch.manual_seed(0)
    drawn = windows.buffer("train", batch_size=4000).sample()["task_id"]
    assert abs((drawn == 0).float().mean().item() - 0.5) < 0.03, "each of the two tasks half the time"
    windows.balance_tasks = False
    drawn = windows.buffer("train", batch_size=4000).sample()["task_id"]
    share = (11 * counts[0] / (11 * counts[0] + counts[1])).item()
    assert abs((drawn == 0).float().mean().item() - share) < 0.03, "uniform over windows"


def test_balance_tasks_defaults_to_the_imbalance_of_the_demos(mw_demos):
    windows = DemoWindows(mw_demos, val_fraction=0.25)
    counts = torch.bincount(windows.train["task_id"]).float()
    assert windows.task_imbalance == pytest.approx((counts.max() / counts.min()).item())
    assert windows.balance_tasks == (windows.task_imbalance > 2.0)
    assert DemoWindows(mw_demos, val_fraction=0.25, balance_tasks=True).balance_tasks
