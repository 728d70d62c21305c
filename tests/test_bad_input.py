"""Bad input and hostile files (issue 14): no code runs from a model file, no path leaves its
folder, every refusal is one line and a non-zero exit, nothing recorded is lost.

The README's "Bad input -> what you get" table names the test of each case."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import REPO, pongexp_cmd

DEMO = str(REPO / "studies" / "demo.toml")


def run(args, env, cwd, timeout=300):
    return subprocess.run(
        [*pongexp_cmd(), *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout
    )


def one_line_error(out, needle: str) -> str:
    """Assert a non-zero exit with exactly one line on stderr, ``error: ...`` naming
    ``needle``; returns that line."""
    assert out.returncode != 0, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), out.stderr[-3000:]
    assert needle in lines[0], lines[0]
    return lines[0]


def tree(root: Path) -> set[str]:
    """Every path under ``root`` (files and folders), relative."""
    return {str(p.relative_to(root)) for p in root.rglob("*")}


# --- 1. no code runs when a model is loaded ---------------------------------------------------
class Payload:
    """Unpickling this runs ``touch MARKER`` (what an attacker would put in a model file)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def hostile_pickle(path: Path, marker: Path) -> None:
    """Write a torch file whose unpickling creates ``marker``, and prove that it does (an
    ordinary ``torch.load(weights_only=False)`` in a child process), so a test that finds no
    marker afterwards has really been given a live payload."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"net": Payload(marker)}, path)
    code = f"import torch; torch.load({str(path)!r}, weights_only=False)"
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, timeout=120)
    assert marker.exists(), "the payload did not run: the test would prove nothing"
    marker.unlink()


def old_format_model(folder: Path, marker: Path) -> Path:
    """A model folder as the TorchScript-era pongexp (mlflow.pytorch) wrote it, whose
    data/model.pth is a hostile pickle."""
    folder.mkdir(parents=True)
    (folder / "MLmodel").write_text(
        "flavors:\n  pytorch:\n    model_data: data\n    pytorch_version: 2.13.0\n"
        "metadata:\n  memory: none\n  obs_shape: [4, 80, 64]\n"
    )
    hostile_pickle(folder / "data" / "model.pth", marker)
    return folder


def new_format_model(folder: Path, marker: Path) -> Path:
    """A model folder in today's format (policy.json + weights.pt) whose weights.pt is a
    hostile pickle, with a matching checksum."""
    hostile_pickle(folder / "weights.pt", marker)
    digest = hashlib.sha256((folder / "weights.pt").read_bytes()).hexdigest()
    policy = {
        "format": "pongexp-policy",
        "format_version": 1,
        "memory": "none",
        "obs_shape": [4, 80, 64],
        "n_actions": 6,
        "weights": "weights.pt",
        "weights_sha256": digest,
        "meta": {"study": "evil", "game": "pong"},
    }
    (folder / "policy.json").write_text(json.dumps(policy))
    (folder / "MLmodel").write_text("flavors:\n  pongexp:\n    format: pongexp-policy\n")
    return folder


@pytest.mark.parametrize("make", [old_format_model, new_format_model])
def test_crafted_model_folder_runs_no_code_at_evaluate(make, cli_env, tmp_path):
    marker = tmp_path / "PWNED"
    folder = make(tmp_path / "model", marker)
    out = run(["evaluate", str(folder), "--games", "1"], cli_env, tmp_path)
    one_line_error(out, "cannot load model")
    assert not marker.exists()  # the payload never ran


def _register_crafted(uri: str, folder: Path, study: str) -> None:
    """Register ``folder`` as a version of pong-dqn-none tagged with ``study``, as anyone
    with access to a shared tracking server could."""
    from mlflow.tracking import MlflowClient

    c = MlflowClient(uri, uri)
    exp = c.create_experiment(study)
    r = c.create_run(exp)
    c.log_artifacts(r.info.run_id, str(folder), "model")
    c.set_terminated(r.info.run_id)
    try:
        c.create_registered_model("pong-dqn-none")
    except Exception:  # noqa: BLE001 - exists already
        pass
    mv = c.create_model_version(
        "pong-dqn-none", f"{r.info.artifact_uri}/model", run_id=r.info.run_id
    )
    for k, v in {"pongexp.study": study, "pongexp.seed": "0"}.items():
        c.set_model_version_tag("pong-dqn-none", mv.version, k, v)


@pytest.mark.parametrize("make", [old_format_model, new_format_model])
def test_crafted_registered_model_runs_no_code_at_report(make, store, cli_env, tmp_path):
    marker = tmp_path / "PWNED"
    _register_crafted(store, make(tmp_path / "crafted", marker), "evil")
    before = tree(tmp_path)
    out = run(["report", "evil", "--games", "1", "--no-gif"], cli_env, tmp_path)
    one_line_error(out, "cannot load model 'models:/pong-dqn-none/1'")
    assert not marker.exists()  # the payload never ran
    assert not (tmp_path / "reports").exists()  # no report from a refused model
    new = {p for p in tree(tmp_path) - before if not p.startswith("mlartifacts")}
    assert new <= {"mlflow.db-journal"}, new


def test_registered_model_loads_as_exported_policy_without_unpickling(store):
    """The real format round-trips: log_policy -> registry -> load_policy, and the weights
    file is readable with weights_only=True alone."""
    from mlflow.tracking import MlflowClient

    from pongexp.config import make_config
    from pongexp.model_io import WEIGHTS_FILE, load_policy, log_policy
    from pongexp.nets import ExportedPolicy, QNetwork
    from pongexp.tracking import RunTracker

    cfg = make_config({"study": "fmt", "memory": "lstm", "episodes": 1})
    tracker = RunTracker(cfg, store)
    tracker.open()
    torch.manual_seed(1)
    net = QNetwork((4, 80, 64), 6, "lstm")
    version = log_policy(tracker, net, {"memory": "lstm", "study": "fmt", "game": "pong"})
    c = MlflowClient(store, store)
    mv = c.get_model_version("pong-dqn-lstm", version)
    assert mv.run_id == tracker.run_id and mv.tags["pongexp.study"] == "fmt"
    pol = load_policy(f"models:/pong-dqn-lstm/{version}", store)
    assert isinstance(pol.module, ExportedPolicy) and pol.recurrent
    obs = torch.randint(0, 255, (3, 4, 80, 64), dtype=torch.uint8)
    h = torch.randn(1, 3, 256)
    with torch.no_grad():
        q, h2, _ = pol.module(obs, h, h.clone())
        want, (wh, _) = net(obs.unsqueeze(0), (h, h.clone()))
    assert torch.equal(q, want.squeeze(0)) and torch.equal(h2, wh)
    weights = next(Path(store[len("sqlite:///") :]).parent.glob(f"mlartifacts/**/{WEIGHTS_FILE}"))
    state = torch.load(weights, weights_only=True)
    assert set(state) == set(net.state_dict())


# --- 2. names that become paths stay in their folders -----------------------------------------
def test_study_name_that_leaves_its_folders_writes_nothing(cli_env, tmp_path):
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    study = work / "escape.toml"
    study.write_text('[study]\nname = "../../escape"\n[run]\nepisodes = 1\n')
    env = {**cli_env, "MLFLOW_TRACKING_URI": f"sqlite:///{work / 'mlflow.db'}"}
    before = tree(tmp_path)
    out = run(["train", "--study", str(study), "-q"], env, work)
    one_line_error(out, "study.name")
    assert tree(tmp_path) == before  # nothing written anywhere: no store, no artifacts
    assert not (tmp_path / "escape").exists()


def test_report_name_that_leaves_reports_writes_nothing(cli_env, tmp_path):
    work = tmp_path / "w"
    work.mkdir()
    before = tree(tmp_path)
    out = run(["report", "../x", "--games", "1"], cli_env, work)
    one_line_error(out, "study.name")
    assert tree(tmp_path) == before and not (tmp_path / "x").exists()


def test_experiment_outside_the_artifact_root_is_refused(tmp_path):
    from pongexp.tracking import TrackingError, _artifact_root

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    assert _artifact_root(uri, "demo") == (tmp_path / "mlartifacts" / "demo").as_uri()
    for name in ("../x", "..", "a/b", "/abs"):
        with pytest.raises(TrackingError, match="plain folder name"):
            _artifact_root(uri, name)
    assert list(tmp_path.iterdir()) == []


# --- 3. a store that would lose everything ----------------------------------------------------
@pytest.mark.parametrize("uri", ["sqlite://", "sqlite:///:memory:"])
def test_in_memory_sqlite_is_refused(uri, cli_env, tmp_path):
    out = run(["train", "--study", DEMO, "-q", "--tracking-uri", uri], cli_env, tmp_path)
    one_line_error(out, "in-memory")
