"""What the MLflow UI compares the study's methods by, read back with MlflowClient: each run's
and model's method, the episode curves by agent step (across a resume, and for runs imported
from an archive written before them), and the test scores the report writes."""

import json
import shutil

import numpy as np
import pytest
from conftest import REPO
from envs import CueEnv, bookkeeping_config, registered_cue_runs

from pongexp import stats
from pongexp.agent.callbacks import Hooks
from pongexp.archive.import_runs import import_archive
from pongexp.config import LABELS
from pongexp.report.models import find_models
from pongexp.report.scores import write_scores
from pongexp.runner import Runner
from pongexp.tracking.run import BY_STEP, RunTracker
from pongexp.tracking.store import mlflow_client


def by_step_pairs(client, run_id: str, key: str) -> list[tuple[int, float]]:
    """(step, value) of every record of ``KEY_by_step``, sorted."""
    return sorted((m.step, m.value) for m in client.get_metric_history(run_id, f"{key}_by_step"))


def expected_pairs(client, run_id: str, key: str) -> list[tuple[int, float]]:
    """(agent steps done, value) of each episode of ``key`` (step: episode index)."""
    steps = {m.step: int(m.value) for m in client.get_metric_history(run_id, "episode_steps")}
    return sorted((steps[m.step], m.value) for m in client.get_metric_history(run_id, key))


def test_a_resumed_run_names_its_method_and_has_each_episode_once_by_agent_step(store):
    cfg = bookkeeping_config("cmp", episodes=6).replace(
        num_envs=1, algorithm="sarsa", memory="lstm", register_model=True
    )

    def stop_at_the_fourth(i, rewards):
        if i == 3:  # after the checkpoint of 3 episodes: the 4th is played again on resume
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        Runner(
            cfg,
            RunTracker(cfg, store),
            env=CueEnv(1),
            progress=False,
            callbacks=[Hooks(on_episode=stop_at_the_fourth)],
        ).run()
    res = Runner(cfg, RunTracker(cfg, store), env=CueEnv(1), progress=False).run()
    assert res.resumed_from == 3 and res.status == "finished"
    client = mlflow_client(store)
    run = client.get_run(res.run_id)
    assert run.data.tags["pongexp.method"] == "SARSA+LSTM" == LABELS[("sarsa", "lstm")]
    (version,) = client.search_model_versions("name = 'pong-sarsa-lstm'")
    assert version.tags["pongexp.method"] == "SARSA+LSTM"
    found = client.search_runs(
        [run.info.experiment_id], filter_string="tags.`pongexp.method` = 'SARSA+LSTM'"
    )
    assert [r.info.run_id for r in found] == [res.run_id]
    for key in BY_STEP:
        assert sorted(m.step for m in client.get_metric_history(res.run_id, key)) == list(range(6))
        pairs = by_step_pairs(client, res.run_id, key)
        assert pairs == expected_pairs(client, res.run_id, key) and len(pairs) == 6, key
    assert [s for s, _ in by_step_pairs(client, res.run_id, "episode_reward")] == [
        5 * i for i in range(1, 7)
    ]  # CueEnv(1): a game every 5 agent steps


def test_an_archive_of_older_runs_gets_methods_and_curves_by_agent_step_at_import(
    tmp_path, empty_store
):
    # one run of the study's archive, written before runs carried either
    src = REPO / "results" / "fast" / "archive"
    manifest = json.loads((src / "manifest.json").read_text())
    (name,) = [r for r in manifest["runs"] if r.startswith("sarsa-none-s1-")]
    archive = tmp_path / "archive"
    shutil.copytree(src / "runs" / name, archive / "runs" / name)
    old = json.loads((archive / "runs" / name / "run.json").read_text())
    metrics = json.loads((archive / "runs" / name / "metrics.json").read_text())
    assert "pongexp.method" not in old["tags"] and "episode_reward_by_step" not in metrics
    (archive / "manifest.json").write_text(json.dumps({**manifest, "runs": [name]}))
    uri = empty_store(tmp_path / "store")
    assert import_archive(archive, uri, progress=lambda s: None) == (1, 0)
    client = mlflow_client(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("fast").experiment_id])
    assert run.data.tags["pongexp.method"] == "SARSA"
    (version,) = client.search_model_versions("name = 'pong-sarsa-none'")
    assert version.tags["pongexp.method"] == "SARSA"
    episodes = len(metrics["episode_reward"])
    for key in BY_STEP:
        pairs = by_step_pairs(client, run.info.run_id, key)
        assert pairs == expected_pairs(client, run.info.run_id, key) and len(pairs) == episodes
        # what the archive held is there as it was
        assert len(client.get_metric_history(run.info.run_id, key)) == episodes


def _history(client, run_id: str, key: str) -> list[float]:
    return [
        m.value for m in sorted(client.get_metric_history(run_id, key), key=lambda m: m.timestamp)
    ]


def test_test_scores_on_runs_and_model_versions_are_written_once_and_replaced_by_other_games(
    tmp_path, empty_store
):
    uri = empty_store(tmp_path)
    registered_cue_runs(uri, "cmp", [("dqn", "none", 0), ("dqn", "none", 1)])
    client = mlflow_client(uri)
    models = find_models(client, "cmp")
    for m, rewards in zip(models, ([1.0, -3.0, 5.0, 2.0], [-21.0, 0.0, 4.0, 4.0]), strict=True):
        m.rewards = np.array(rewards)
    line = write_scores(client, models, games=4, seed=7)
    assert (
        line == "test scores (4 games on test seed 7) written onto 2 runs and their model versions"
    )

    def check(models, games, seed):
        for m in models:
            run = client.get_run(m.run_id).data
            assert run.metrics["test_reward_mean"] == pytest.approx(m.rewards.mean())
            assert run.metrics["test_reward_iqm"] == pytest.approx(stats.iqm(m.rewards))
            assert run.tags["pongexp.test_games"] == str(games)
            assert run.tags["pongexp.test_seed"] == str(seed)
            tags = client.get_model_version(m.name, m.version).tags
            assert float(tags["pongexp.test_reward_mean"]) == m.rewards.mean()
            assert float(tags["pongexp.test_reward_iqm"]) == stats.iqm(m.rewards)
            assert (tags["pongexp.test_games"], tags["pongexp.test_seed"]) == (
                str(games),
                str(seed),
            )

    check(models, 4, 7)
    # the same games again: nothing written
    again = write_scores(client, models, games=4, seed=7)
    assert again == "test scores (4 games on test seed 7): already on the 2 runs and model versions"
    for m in models:
        for key in ("test_reward_mean", "test_reward_iqm"):
            assert len(client.get_metric_history(m.run_id, key)) == 1
    # other games: the tags overwritten, the new values logged as the latest
    models[0].rewards = np.array([2.0, 2.0])
    models[1].rewards = np.array([-1.0, 3.0])
    other = write_scores(client, models, games=2, seed=0)
    assert other == (
        "test scores (2 games on test seed 0) written onto 2 runs and their model versions; "
        "2 of them held 4 games on test seed 7: tags overwritten, the new values logged as the "
        "latest"
    )
    check(models, 2, 0)
    assert _history(client, models[1].run_id, "test_reward_mean") == [-3.25, 1.0]
