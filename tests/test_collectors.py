"""Collection on TorchRL's engines: ``multiproc`` and ``ray`` step the same envs as ``local`` — complete
trajectories, GRPO groups sharing reset seeds, fresh weights after ``update_policy_weights_``, and evaluations
whose episodes equal the local ones."""

import copy
import importlib.util
import os
import signal
from functools import partial

import pytest
import torch
from torchrl.envs.utils import ExplorationType

from torchrl_oat import keys
from torchrl_oat.agent import TokenAgent
from torchrl_oat.collectors import batched_env, make_collector
from torchrl_oat.envs import make_env
from torchrl_oat.evaluation import evaluate_agent
from torchrl_oat.normalize import ActionNormalizer
from torchrl_oat.objectives import TOKEN_LOG_PROB_KEY
from torchrl_oat.policy import TokenPolicy
from torchrl_oat.rl import GROUP_KEY, RLConfig, collected, finetune, trajectory_stats
from torchrl_oat.tokenizers import BinTokenizer

TASKS = ["coffee-pull", "box-close"]
ENGINES = ["multiproc", pytest.param("ray", marks=pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                                                                     reason="ray is not installed"))]


@pytest.fixture(scope="module", autouse=True)
def ray_runtime():
    """One local Ray for the module's tests (its start-up is the slow part); collectors find it running."""
    if importlib.util.find_spec("ray") is None:
        yield
        return
    import ray

    ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def agent():
    torch.manual_seed(0)
    tok = BinTokenizer(ActionNormalizer(-torch.ones(4), torch.ones(4)), horizon=8, num_bins=16)
    policy = TokenPolicy(obs_dim=39, num_tasks=2, vocab_size=tok.vocab_size, num_tokens=tok.num_tokens, width=16,
                         depth=1).eval()
    return TokenAgent(tok, policy, suite="metaworld", tasks=TASKS, num_exec=8)


def factories(agent, groups=2, size=2):
    return [partial(agent.make_env, TASKS[g % 2], seed=100 + g, max_steps=24, reward="sum")
            for g in range(groups) for _ in range(size)]


def first_batches(collector, n):
    try:
        return [batch for batch, _ in zip(collector, range(n), strict=False)]
    finally:
        collector.shutdown()


def episode_seeds(batch):
    return sorted(batch[GROUP_KEY][batch["next", "done"].reshape(-1)].tolist())


@pytest.fixture(scope="module")
def local_batches(agent):
    return first_batches(make_collector(factories(agent), agent.actor(), trajs_per_batch=4, parallel=False), 2)


@pytest.fixture(scope="module")
def local_evaluation(agent):
    return evaluate_agent(agent, episodes_per_task=3, num_envs=4, max_steps=24, progress=False, parallel=False,
                          exploration=ExplorationType.DETERMINISTIC)


@pytest.mark.parametrize("engine", ENGINES)
def test_workers_collect_the_local_episodes_in_groups_with_the_last_update(agent, local_batches, engine):
    policy = copy.deepcopy(agent.policy)
    collector = make_collector(factories(agent), policy.with_prefix(None), trajs_per_batch=4, collector=engine,
                               workers=2, group=2, max_traj_len=3)
    try:
        iterator = iter(collector)
        first = next(iterator)
        with torch.no_grad():  # an "update"
            for p in policy.parameters():
                p.add_(torch.randn_like(p) * 0.5)
        collector.update_policy_weights_()
        second = next(iterator)
    finally:
        collector.shutdown()
    for mine, theirs in zip([first, second], local_batches, strict=True):
        stats = trajectory_stats(mine)
        assert stats["episodes"] == 4 and mine["next", "done"].reshape(-1)[-1]  # complete trajectories
        assert stats["env_steps"] == 4 * 24  # nothing succeeds: whole episodes
        seeds = episode_seeds(mine)
        assert seeds[0] == seeds[1] and seeds[2] == seeds[3] and seeds[1] != seeds[2]  # groups of two
        assert seeds == episode_seeds(theirs)  # the same initial states as the local collector's
    # the workers acted with the updated weights: their recorded log-probs are the updated policy's
    with torch.no_grad():
        recomputed = policy.get_dist(second).log_prob(second[keys.ACTION_TOKENS_KEY])
        before = agent.policy.get_dist(second).log_prob(second[keys.ACTION_TOKENS_KEY])
    torch.testing.assert_close(recomputed, second[TOKEN_LOG_PROB_KEY], atol=2e-5, rtol=0)
    assert not torch.allclose(before, second[TOKEN_LOG_PROB_KEY], atol=1e-3)  # the update did change them


@pytest.mark.parametrize("engine", ENGINES)
def test_an_evaluation_on_workers_runs_the_local_episodes(agent, local_evaluation, engine):
    local = local_evaluation
    theirs = evaluate_agent(agent, episodes_per_task=3, num_envs=4, max_steps=24, progress=False, collector=engine,
                            workers=2, exploration=ExplorationType.DETERMINISTIC)
    assert theirs["episodes"] == local["episodes"] == 6
    for name in ("success_by_task", "return_by_task", "env_steps", "decisions", "tokens_by_decision"):
        assert theirs[name] == local[name], name


def test_finetune_on_a_multiprocess_collector(agent):
    policy = copy.deepcopy(agent.policy)
    tuned = TokenAgent(agent.tokenizer, policy, suite="metaworld", tasks=TASKS, num_exec=8)
    cfg = RLConfig(group_size=2, num_envs=4, trajs_per_iter=4, iterations=2, max_steps=24, reward="sum",
                   collector="multiproc", workers=2, progress=False)
    record = finetune(tuned, cfg)
    assert record["iteration"] == 2 and record["env_steps"] == 8 * 24 and record["history"][-1]["updates"] >= 1


def test_engines_and_worker_counts_are_checked(agent):
    with pytest.raises(ValueError, match="collector must be one of"):
        RLConfig(collector="slurm")
    with pytest.raises(ValueError, match="do not split into 3 workers"):
        make_collector(factories(agent), agent.actor(), trajs_per_batch=3, collector="multiproc", workers=3, group=2)


def test_a_killed_worker_stops_the_collection_with_an_error_that_names_it(agent):
    collector = make_collector(factories(agent), agent.actor(), trajs_per_batch=4, collector="multiproc", workers=2,
                               group=2)
    record = {"iteration": 3}
    batches = collected(collector, RLConfig(collector="multiproc"), record)
    try:
        next(batches)
        os.kill(collector.procs[1].pid, signal.SIGKILL)
        with pytest.raises(RuntimeError, match=r"multiproc collection failed during iteration 4 .*worker 1 \(exit "
                                               r"code -9\).*holds the 3 completed iterations"):
            next(batches)
    finally:
        collector.shutdown()


def test_a_sampled_evaluation_on_workers_depends_on_its_seed_not_on_the_caller(agent):
    """The workers seed the generator their policy copies sample from: the same seed draws the same ids whatever
    state the calling process is in, and the caller's generator is left alone."""
    kwargs = dict(episodes_per_task=2, num_envs=4, max_steps=24, progress=False, collector="multiproc", workers=2)
    torch.manual_seed(1)
    unmoved = torch.rand(3)
    torch.manual_seed(1)
    a = evaluate_agent(agent, **kwargs)
    assert torch.equal(torch.rand(3), unmoved), "the caller's generator continues as if nothing ran"
    torch.manual_seed(2)
    b = evaluate_agent(agent, **kwargs)
    assert a["return_by_task"] == b["return_by_task"]
    assert (a["sampling_seed"], a["collector"], a["workers"]) == (b["sampling_seed"], "multiproc", 2)


built = []


def counted_env(task: str):
    built.append(task)
    return make_env("metaworld", task, tasks=TASKS, max_steps=4)


@pytest.mark.parametrize("parallel", [False, True])
def test_a_batched_env_builds_each_env_once_and_reads_the_specs_from_one_more(parallel):
    """TorchRL builds one more env in this process for the specs (not one more per env); each env is its own
    factory's, in order."""
    built.clear()
    env = batched_env([partial(counted_env, task) for task in TASKS for _ in range(2)], parallel=parallel)
    try:
        td = env.reset()
        assert td[keys.TASK].argmax(-1).tolist() == [0, 0, 1, 1]
        assert env.rollout(3, break_when_any_done=False).shape == (4, 3)
    finally:
        env.close()
    assert built == (["coffee-pull"] if parallel else ["coffee-pull"] + [t for t in TASKS for _ in range(2)])

