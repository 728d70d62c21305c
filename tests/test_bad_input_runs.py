"""Bad input that skipped work or misattributed it (a lost queue, a silent restart, an adopted
half-import, a setting ignored), and input that reached the store before it was known good.

The table of docs/bad-input.md names the test of each case."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from pongexp.archive.write import ArchiveError, export_study, import_archive

STUDY = "runs"


def _cue_train(cfg, uri: str, **kw):
    from envs import CueEnv

    from pongexp.runner import Runner
    from pongexp.tracking.run import RunTracker

    return Runner(cfg, RunTracker(cfg, uri), env=CueEnv(2), progress=False, **kw).run()


def _cue_cfg(seed: int = 0, episodes: int = 2):
    from dataclasses import replace

    from envs import bookkeeping_config

    return replace(bookkeeping_config(STUDY, episodes), seed=seed)


def new_store(folder: Path) -> str:
    """The URI of a store in ``folder``, not yet created."""
    folder.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{folder / 'mlflow.db'}"


@pytest.fixture(scope="module")
def archive(tmp_path_factory, empty_store) -> Path:
    """An archive of two finished runs (seeds 0 and 1) of study ``runs`` on CueEnv."""
    root = tmp_path_factory.mktemp("source")
    uri = empty_store(root / "store")
    for seed in (0, 1):
        assert _cue_train(_cue_cfg(seed), uri).status == "finished"
    assert export_study(STUDY, root / "archive", uri, progress=lambda s: None) == 2
    return root / "archive"


def _runs_of(uri: str) -> list:
    client = MlflowClient(uri, uri)
    exp = client.get_experiment_by_name(STUDY)
    return [] if exp is None else client.search_runs([exp.experiment_id], run_view_type=3)


# --- import: the whole archive checked before anything is written ----------------------------
@pytest.mark.parametrize(
    "value", ["NaN", "Infinity", "-Infinity", "1" + "0" * 400], ids=["nan", "inf", "-inf", "big"]
)
def test_a_metric_no_float_holds_is_refused_before_the_store_is_written(value, archive, tmp_path):
    # once: NaN and Infinity imported (every report of the study failed or printed a 309-digit
    # step count), and an int beyond a float's range a traceback with the first run written
    bad = tmp_path / "bad"
    shutil.copytree(archive, bad)
    last = sorted((bad / "runs").iterdir())[-1]
    metrics = json.loads((last / "metrics.json").read_text())
    key = sorted(metrics)[0]
    text = json.dumps(metrics).replace(
        json.dumps(metrics[key][0]), f"[{metrics[key][0][0]}, {metrics[key][0][1]}, {value}]", 1
    )
    (last / "metrics.json").write_text(text)
    uri = new_store(tmp_path / "b")
    with pytest.raises(ArchiveError, match="is not a finite number") as refused:
        import_archive(bad, uri, progress=lambda s: None)
    assert "\n" not in str(refused.value) and last.name in str(refused.value)
    assert not (tmp_path / "b" / "mlflow.db").exists()  # checked before the store is opened
