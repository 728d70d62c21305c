"""The four methods learn: small synthetic tasks whose answers are known (tests/envs.py)."""

import pytest
import torch
from envs import CueEnv, MemoryEnv
from mlflow.tracking import MlflowClient

from pongexp.agent.callbacks import Hooks
from pongexp.agent.nets import ExportedPolicy
from pongexp.agent.play import play
from pongexp.agent.trainer import Trainer
from pongexp.config import make_config
from pongexp.runner import Runner
from pongexp.tracking import checkpoint
from pongexp.tracking.policy_load import load_policy
from pongexp.tracking.run import RunTracker

METHODS = [("dqn", "none"), ("dqn", "lstm"), ("sarsa", "none"), ("sarsa", "lstm")]


def small_task_config(env, algorithm, memory, steps, **kw):
    """The settings every synthetic-task run here shares; ``kw`` overrides them."""
    values = dict(
        algorithm=algorithm,
        memory=memory,
        num_envs=env.num_envs,
        episodes=0,
        total_steps=steps,
        lr=1e-3,
        batch_size=64,
        replay_size=4000,
        learning_starts=500,
        train_every=4,
        target_update=200,
        eps_decay_steps=steps // 2,
        eps_end=0.05,
        gamma=0.9,
        seq_len=8,
        burn_in=4,
        log_every=10**9,
    )
    return make_config({**values, **kw})


def fit(make_env, algorithm, memory, steps, **kw):
    env = make_env()
    cfg = small_task_config(env, algorithm, memory, steps, **kw)
    trainer = Trainer(cfg, env=env, progress=False)
    trainer.run()
    rewards, _ = play(ExportedPolicy(trainer.agent.net).eval(), make_env(), 200, seed=123)
    return rewards.mean()


@pytest.mark.slow  # up to 2,500 steps of learning per method
@pytest.mark.parametrize("algorithm, memory", METHODS)
def test_every_method_solves_a_fully_observable_task(algorithm, memory):
    # optimum 5 per game, uniform random 5/3; trained until its last 40 games average 4.7
    # (about where ε has decayed), then scored greedily on games of their own
    score = fit(
        lambda: CueEnv(4), algorithm, memory, 2500, train_every=2, stop_reward=4.7, stop_window=40
    )
    assert score >= 4.5


# Each algorithm on each side of the task, each side with 1-step and with 3-step returns
# (sequences unroll further): that LSTM methods learn at all is the fully observable test's job.
MEMORY_CASES = [("dqn", "lstm", 1), ("sarsa", "lstm", 3), ("sarsa", "none", 1), ("dqn", "none", 3)]


@pytest.mark.slow  # up to 8,000 steps of learning per case
@pytest.mark.parametrize("algorithm, memory, n_step", MEMORY_CASES)
def test_only_lstm_methods_solve_a_task_that_needs_memory(algorithm, memory, n_step):
    # the cue leaves the 4-frame stack 4 steps before the question: memoryless -> 0, perfect -> +1;
    # each case trains until its last 64 games average 0.85 (which no memoryless policy reaches:
    # it trains all 8,000 steps), then is scored greedily on games of its own
    score = fit(
        lambda: MemoryEnv(8, delay=6),
        algorithm,
        memory,
        8000,
        n_step=n_step,
        stop_reward=0.85,
        stop_window=64,
    )
    if memory == "lstm":
        assert score >= 0.8
    else:
        assert abs(score) <= 0.3


def test_a_run_ends_once_its_recent_mean_reward_reaches_stop_reward():
    # CueEnv(4): random play earns 5/3 per game, so a mean of 4.6 over 20 games means learned
    env = CueEnv(4)
    cfg = small_task_config(
        env,
        "dqn",
        "none",
        20000,
        stop_reward=4.6,
        stop_window=20,
        train_every=2,
        eps_decay_steps=2000,
        eps_end=0.0,
    )
    trainer = Trainer(cfg, env=env, progress=False)
    res = trainer.run()
    assert res.steps < cfg.total_steps  # stopped by the reward, not the step budget
    assert sum(res.rewards[-20:]) / 20 >= 4.6
    assert sum(res.rewards[-21:-1]) / 20 < 4.6  # and at the first episode that reached it


def test_the_final_net_is_evaluated_once_even_when_the_last_step_is_off_the_grid():
    # 4 games: 4 agent steps a step, so the run ends at step 64, not a multiple of eval_every
    env = CueEnv(4)
    cfg = small_task_config(env, "dqn", "none", 64, eval_every=3, eval_games=1)
    res = Trainer(cfg, env=env, progress=False, eval_env=CueEnv(1)).run()
    steps = [s for s, _ in res.evals]
    assert len(steps) > 5 and steps[-1] == res.steps
    assert len(set(steps)) == len(steps)  # no step evaluated twice


@pytest.mark.slow  # 2,500 steps of learning per case
@pytest.mark.parametrize("register", ["best", "final"])
def test_evaluations_are_logged_by_step_and_best_registers_the_best_snapshot(store, register):
    # learn CueEnv, then break the net at the very end (all Q = 0: always action 0, 5/3 per
    # game): the final net plays badly, the best-evaluated snapshot well
    env, total = CueEnv(4), 2500
    cfg = small_task_config(
        env, "dqn", "none", total, train_every=2, eval_every=500, eval_games=40, register=register
    )
    runner = Runner(cfg, RunTracker(cfg, store), env=env, progress=False, eval_env=CueEnv(8))
    trainer = runner.trainer

    def break_at_the_end(index, rewards):
        if trainer.agent.steps >= total - 4:
            with torch.no_grad():
                trainer.agent.net.head[-1].weight.zero_()
                trainer.agent.net.head[-1].bias.zero_()

    seen = []
    hooks = Hooks(on_episode=break_at_the_end, on_eval=lambda evals: seen.append(list(evals)))
    trainer.callbacks.append(hooks)
    res = runner.run()
    client = MlflowClient(store, store)
    evals = sorted(client.get_metric_history(res.run_id, "eval_reward_mean"), key=lambda m: m.step)
    assert [m.step for m in evals] == [500, 1000, 1500, 2000, 2500]  # by step, the final too
    # the curve as the run returns it, as the hook saw it grow, and as its checkpoint keeps it
    assert res.evals == [(m.step, m.value) for m in evals] and seen[-1] == res.evals
    assert [len(x) for x in seen] == [1, 2, 3, 4, 5]
    kept = checkpoint.load(client, res.run_id, cfg.config_hash)["evals"]
    assert [tuple(x) for x in kept] == res.evals
    assert max(m.value for m in evals[:-1]) >= 4.5 and evals[-1].value <= 2.5
    assert len(client.get_metric_history(res.run_id, "eval_reward_iqm")) == 5
    policy = load_policy(f"models:/{cfg.registered_model_name}/{res.model_version}", store)
    score = play(policy.module, CueEnv(4), 200, seed=7)[0].mean()
    if register == "best":
        best = max(evals[:-1], key=lambda m: (m.value, m.step))
        assert policy.meta["snapshot"] == "best" and policy.meta["snapshot_steps"] == best.step
        assert score >= 4.5
    else:
        assert policy.meta["snapshot"] == "final" and score <= 2.5


@pytest.mark.parametrize("minutes", [0.0, 1e-9])
def test_checkpoint_minutes_shows_the_metrics_in_mlflow_before_the_run_ends(store, minutes):
    # checkpoint_every far beyond the run: only the clock can checkpoint (and flush) mid-run
    env = CueEnv(4)
    cfg = small_task_config(
        env, "dqn", "none", 80, checkpoint_every=10**6, checkpoint_minutes=minutes
    )
    runner = Runner(cfg, RunTracker(cfg, store), env=env, progress=False)
    client = MlflowClient(store, store)
    seen = []

    def look(index, rewards):
        if index == 12:
            seen.extend(client.get_metric_history(runner.tracker.run_id, "episode_reward"))

    runner.trainer.callbacks.append(Hooks(on_episode=look))
    res = runner.run()
    assert res.status == "finished"
    if minutes:  # every episode end so far was past its deadline: episodes 0-11 are shown
        assert sorted(m.step for m in seen) == list(range(12))
    else:
        assert seen == []
    final = client.get_metric_history(res.run_id, "episode_reward")
    assert sorted(m.step for m in final) == list(range(res.episodes))  # none twice, none lost
