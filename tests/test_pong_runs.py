"""Real ALE Pong runs tracked in a real (temporary) MLflow store, read back with MlflowClient."""

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, ctrl_c_as_from_a_terminal, pongexp_cmd
from mlflow.tracking import MlflowClient

from pongexp.config import load_study
from pongexp.runner import train
from pongexp.runtime import cpu_name

pytestmark = pytest.mark.slow

TINY = {  # episodes cut at 2000 frames: 500 agent steps, well past learning_starts
    "num_envs": 2,
    "episodes": 2,
    "total_steps": 0,
    "max_episode_frames": 2000,
    "learning_starts": 300,
    "train_every": 16,
    "batch_size": 16,
    "seq_len": 4,
    "burn_in": 2,
    "replay_size": 4000,
    "checkpoint_every": 1,
    "log_every": 200,
    "precision": "fp32",
}


def tiny_cfg(algorithm, memory, **kw):
    study = load_study(REPO / "studies" / "demo.toml")
    return study.run_config({**TINY, "algorithm": algorithm, "memory": memory, **kw})


@pytest.mark.parametrize(
    "algorithm, memory", [("dqn", "none"), ("dqn", "lstm"), ("sarsa", "none"), ("sarsa", "lstm")]
)
def test_short_pong_run_is_a_complete_mlflow_run(store, algorithm, memory):
    cfg = tiny_cfg(algorithm, memory)
    res = train(cfg, store, progress=False)
    assert res.status == "finished" and res.episodes == 2
    c = MlflowClient(store, store)
    run = c.get_run(res.run_id)
    assert run.info.status == "FINISHED" and run.info.run_name == f"{algorithm}-{memory}-s0"
    exp = c.get_experiment(run.info.experiment_id)
    assert exp.name == "demo"
    tags = run.data.tags
    assert tags["pongexp.algorithm"] == algorithm and tags["pongexp.memory"] == memory
    assert tags["pongexp.cell"] == cfg.cell_key and tags["pongexp.config_hash"] == cfg.config_hash
    assert run.data.params == cfg.to_params()
    hist = c.get_metric_history(res.run_id, "episode_reward")
    assert sorted(m.step for m in hist) == [0, 1]
    assert all(-21 <= m.value <= 21 for m in hist)
    steps = [
        m.value
        for m in sorted(c.get_metric_history(res.run_id, "episode_steps"), key=lambda m: m.step)
    ]
    assert steps == sorted(steps) and steps[-1] <= res.steps
    assert run.data.metrics["total_steps"] == res.steps and run.data.metrics["total_episodes"] == 2
    assert run.data.metrics["wall_seconds"] > 0
    assert len(c.get_metric_history(res.run_id, "loss")) >= 1
    arts = [a.path for a in c.list_artifacts(res.run_id, "checkpoints")]
    assert "checkpoints/latest.json" in arts and any(a.endswith(".pt") for a in arts)
    mv = c.get_model_version(cfg.registered_model_name, res.model_version)
    assert mv.run_id == res.run_id
    assert mv.tags["pongexp.study"] == "demo" and mv.tags["pongexp.seed"] == "0"
    assert mv.tags["pongexp.run_id"] == res.run_id
    # the registered model loads and plays without the training code's classes
    from pongexp.tracking.policy_load import load_policy

    pol = load_policy(f"models:/{cfg.registered_model_name}/{mv.version}", store)
    assert pol.meta["memory"] == memory
    import torch

    q, h, _ = pol.module(
        torch.zeros(3, 4, 80, 64, dtype=torch.uint8), torch.zeros(1, 3, 256), torch.zeros(1, 3, 256)
    )
    assert q.shape == (3, 6)
    # its last checkpoint (runs:/ID, what a stopped run offers) holds the same, final net
    ckpt = load_policy(f"runs:/{res.run_id}", store)
    assert ckpt.meta["checkpoint_episodes"] == 2 and ckpt.meta["memory"] == memory
    final, held = pol.module.state_dict(), ckpt.module.state_dict()
    assert final.keys() == held.keys() and all(torch.equal(final[k], held[k]) for k in final)
    # running the finished cell again does nothing
    assert train(cfg, store, progress=False).status == "skipped"


def test_same_seed_and_threads_give_the_same_run(store):
    import torch

    cfg = tiny_cfg("dqn", "none", episodes=2, register_model=False, log_every=50)
    a = train(cfg, store, progress=False)
    b = train(cfg.replace(study="again"), store, progress=False)
    assert a.rewards == b.rewards and a.steps == b.steps
    c = MlflowClient(store, store)
    loss = [
        [
            (m.step, m.value)
            for m in sorted(c.get_metric_history(r.run_id, "loss"), key=lambda m: m.step)
        ]
        for r in (a, b)
    ]
    assert len(loss[0]) >= 3 and loss[0] == loss[1]  # bit for bit, update after update
    tags = [c.get_run(r.run_id).data.tags for r in (a, b)]
    assert {t["pongexp.torch_threads"] for t in tags} == {str(torch.get_num_threads())}
    assert {t["pongexp.precision"] for t in tags} == {"fp32"}  # how it computed, tagged
    assert {t["pongexp.cpu"] for t in tags} == {cpu_name()}
    assert cpu_name().endswith(("(bf16 in hardware: yes)", "(bf16 in hardware: no)"))


def _wait_for_checkpoint(root: Path, proc, timeout=240):
    t0 = time.time()
    while time.time() - t0 < timeout:
        pointers = list(root.glob("mlartifacts/**/checkpoints/latest.json"))
        # metrics are logged right after each checkpoint: once checkpoint 3 exists, those of
        # checkpoint 2 (episodes 0 and 1) are in the store
        if pointers and json.loads(pointers[0].read_text())["episodes"] >= 3:
            return
        assert proc.poll() is None, "training ended before it could be killed"
        time.sleep(0.2)
    raise AssertionError("no checkpoint appeared")


def _train_args() -> list[str]:
    """``pongexp train`` of a 5-episode demo run (500 agent steps each) that checkpoints after
    every episode."""
    return [
        *pongexp_cmd(),
        "train",
        "--study",
        str(REPO / "studies" / "demo.toml"),
        "-q",
        "--set",
        "num_envs=1",
        "--set",
        "episodes=5",
        "--set",
        "max_episode_frames=2000",
        "--set",
        "total_steps=0",
        "--set",
        "checkpoint_every=1",
        "--set",
        "learning_starts=300",
        "--set",
        "train_every=16",
        "--set",
        "batch_size=16",
        "--set",
        'precision="fp32"',
    ]


def test_kill_9_then_resume_continues_the_same_run(store, cli_env, tmp_path):
    args = _train_args()
    proc = subprocess.Popen(
        args, env=cli_env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    _wait_for_checkpoint(tmp_path, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    c = MlflowClient(store, store)
    runs = c.search_runs([c.get_experiment_by_name("demo").experiment_id])
    assert len(runs) == 1 and runs[0].info.status == "RUNNING"
    run_id = runs[0].info.run_id
    first_threads = runs[0].data.tags["pongexp.torch_threads"]
    before = {m.step: m.value for m in c.get_metric_history(run_id, "episode_steps")}
    assert len(before) >= 2
    # the unfinished run's latest checkpoint plays test games
    pointer = json.loads(next(tmp_path.glob("mlartifacts/**/checkpoints/latest.json")).read_text())
    test = subprocess.run(
        [*pongexp_cmd(), "evaluate", f"runs:/{run_id}", "--games", "1"],
        env=cli_env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert test.returncode == 0, test.stderr[-2000:]
    assert f"{pointer['episodes']} episodes): 1 games in" in test.stdout

    # resumed on one torch thread (not part of the cell): the tag keeps both counts
    out = subprocess.run(
        [*args, "--set", "torch_threads=1"],
        env=cli_env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "resumed from episode" in out.stdout
    runs = c.search_runs([c.get_experiment_by_name("demo").experiment_id])
    assert len(runs) == 1 and runs[0].info.run_id == run_id
    assert runs[0].info.status == "FINISHED"
    threads = first_threads if first_threads == "1" else f"{first_threads}, then 1"
    assert runs[0].data.tags["pongexp.torch_threads"] == threads
    for key in ("episode_reward", "episode_steps", "episode_length", "episode_wall_seconds"):
        steps = [m.step for m in c.get_metric_history(run_id, key)]
        assert sorted(steps) == list(range(5)), (key, steps)  # contiguous, no duplicates
    after = {m.step: m.value for m in c.get_metric_history(run_id, "episode_steps")}
    assert all(after[k] == v for k, v in before.items())  # nothing recorded was lost
    vals = [after[k] for k in range(5)]
    assert np.all(np.diff(vals) > 0)  # counters continue from the checkpoint, never restart


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_sigint_and_sigterm_end_the_run_killed(sig, store, cli_env, tmp_path):
    """Ctrl-C and SIGTERM (a scheduler, ``kill``, a grid stopping its workers) both end the
    run KILLED with the reason tagged, never leave it RUNNING, and keep its checkpoints."""
    proc = subprocess.Popen(
        _train_args(),
        env=cli_env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=ctrl_c_as_from_a_terminal,
    )
    _wait_for_checkpoint(tmp_path, proc)
    proc.send_signal(sig)
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, output[-2000:]
    assert "interrupted: progress up to the last checkpoint is kept" in output
    c = MlflowClient(store, store)
    runs = c.search_runs([c.get_experiment_by_name("demo").experiment_id])
    assert len(runs) == 1 and runs[0].info.status == "KILLED"
    stopped = runs[0].data.tags["pongexp.stopped"]
    assert stopped == ("interrupted" if sig == signal.SIGINT else "terminated (SIGTERM)")
    assert next(tmp_path.glob("mlartifacts/**/checkpoints/latest.json")).is_file()
