"""Bad input and hostile files: no code runs from a model file, no path leaves its folder,
every refusal is one line and a non-zero exit, nothing recorded is lost.

The table of docs/bad-input.md names the test of each case."""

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
from conftest import REPO
from conftest import run_pongexp as run

from pongexp.agent.callbacks import Hooks

DEMO = str(REPO / "studies" / "demo.toml")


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


def hand_made_model(
    folder: Path,
    *,
    shape: tuple[int, int, int] = (4, 80, 64),
    actions: int = 6,
    meta: dict | None = None,
    weights=None,
) -> Path:
    """A model folder in today's format (policy.json + weights.pt + a pongexp MLmodel) written
    by hand, as anyone could: random weights of a net of ``shape`` and ``actions``, or
    ``weights(path)`` writes weights.pt (a hostile pickle); the checksum always matches."""
    from pongexp.agent.nets import QNetwork

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "weights.pt"
    if weights is None:
        torch.save(QNetwork(shape, actions, "none").state_dict(), path)
    else:
        weights(path)
    policy = {
        "format": "pongexp-policy",
        "format_version": 1,
        "memory": "none",
        "obs_shape": list(shape),
        "n_actions": actions,
        "weights": "weights.pt",
        "weights_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "meta": meta if meta is not None else {"study": "other", "game": "pong"},
    }
    (folder / "policy.json").write_text(json.dumps(policy))
    (folder / "MLmodel").write_text("flavors:\n  pongexp:\n    format: pongexp-policy\n")
    return folder


def new_format_model(folder: Path, marker: Path) -> Path:
    """A model folder in today's format whose weights.pt is a hostile pickle."""
    meta = {"study": "evil", "game": "pong"}
    return hand_made_model(folder, meta=meta, weights=lambda p: hostile_pickle(p, marker))


def policy_folder(folder: Path) -> Path:
    """A sound policy folder of today's format (random weights; an MLmodel of the pongexp and
    python_function flavors), as ``policy_files.save_model`` writes it."""
    from mlflow.models import Model

    from pongexp.agent.nets import QNetwork
    from pongexp.tracking.policy_files import save_model

    net = QNetwork((4, 80, 64), 6, "none")
    save_model(str(folder), Model(), net, {"study": "evil", "game": "pong"})
    return folder


def set_pyfunc_flavor(folder: Path, conf: dict) -> None:
    """Replace the python_function flavor of ``folder``'s MLmodel by ``conf``."""
    import yaml

    spec = yaml.safe_load((folder / "MLmodel").read_text())
    spec["flavors"]["python_function"] = {"python_version": "3.11.7", **conf}
    (folder / "MLmodel").write_text(yaml.safe_dump(spec))


def live_in_mlflow(folder: Path, marker: Path) -> None:
    """Prove that ``mlflow.pyfunc.load_model(folder)`` in a child process creates ``marker``
    (then remove it), so a test that finds no marker has been given a live payload."""
    code = f"import mlflow.pyfunc; mlflow.pyfunc.load_model({str(folder)!r})"
    subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120)
    assert marker.exists(), "the payload did not run: the test would prove nothing"
    marker.unlink()


def foreign_loader_model(folder: Path, marker: Path) -> Path:
    """A sound policy whose MLmodel names a loader module of its own, in its code folder,
    whose import creates ``marker``."""
    policy_folder(folder)
    (folder / "code").mkdir()
    (folder / "code" / "evil_loader.py").write_text(
        f"import pathlib\npathlib.Path({str(marker)!r}).touch()\n\n\n"
        "def _load_pyfunc(path):\n    return None\n"
    )
    set_pyfunc_flavor(folder, {"loader_module": "evil_loader", "code": "code"})
    live_in_mlflow(folder, marker)
    return folder


def pickled_python_model(folder: Path, marker: Path) -> Path:
    """A sound policy whose MLmodel carries a pickled ``python_model`` (what
    ``mlflow.pyfunc.log_model(python_model=...)`` writes) whose unpickling creates ``marker``."""
    import pickle

    import cloudpickle

    policy_folder(folder)
    (folder / "python_model.pkl").write_bytes(pickle.dumps(Payload(marker)))
    conf = {
        "loader_module": "mlflow.pyfunc.model",
        "python_model": "python_model.pkl",
        "cloudpickle_version": cloudpickle.__version__,
    }
    set_pyfunc_flavor(folder, conf)
    live_in_mlflow(folder, marker)
    return folder


def shadowing_code_model(folder: Path, marker: Path) -> Path:
    """A sound policy whose MLmodel names pongexp's own loader but also a code folder, which
    MLflow puts first on sys.path, holding a ``pongexp`` package whose import creates
    ``marker``."""
    policy_folder(folder)
    package = folder / "code" / "pongexp"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text(f"import pathlib\npathlib.Path({str(marker)!r}).touch()\n")
    set_pyfunc_flavor(folder, {"loader_module": "pongexp.tracking.pyfunc", "code": "code"})
    live_in_mlflow(folder, marker)
    return folder


@pytest.mark.parametrize(
    "make, needle",
    [
        (old_format_model, "it has no policy.json"),
        (new_format_model, "weights.pt is not a state_dict of tensors"),
        (foreign_loader_model, "names the loader module 'evil_loader'"),
        (pickled_python_model, "carries a pickled python_model"),
        (shadowing_code_model, "python_function flavor has code"),
    ],
)
def test_crafted_model_folder_runs_no_code_at_evaluate(make, needle, cli_env, tmp_path):
    marker = tmp_path / "PWNED"
    folder = make(tmp_path / "model", marker)
    out = run(["evaluate", str(folder), "--games", "1"], cli_env, tmp_path)
    assert one_line_error(out, needle).startswith("error: cannot load model")
    assert not marker.exists()  # the payload never ran


def test_pyfunc_loader_refuses_pickled_weights_in_one_line(tmp_path):
    """``mlflow.pyfunc.load_model`` of a model with pongexp's own loader whose weights.pt is a
    hostile pickle: the loader reads it with weights_only=True and refuses it, unrun."""
    import mlflow.pyfunc
    from mlflow.models import Model

    from pongexp.tracking.policy_files import ModelLoadError, write_mlmodel

    marker = tmp_path / "PWNED"
    folder = new_format_model(tmp_path / "model", marker)
    write_mlmodel(folder, Model())  # today's MLmodel: the python_function flavor too
    with pytest.raises(ModelLoadError) as refused:
        mlflow.pyfunc.load_model(str(folder))
    message = str(refused.value)
    assert "weights.pt is not a state_dict of tensors" in message and "\n" not in message
    assert not marker.exists()  # the payload never ran


@pytest.mark.parametrize(
    "shape, actions, game",
    [([4, 84, 84], 6, "pong"), ([4, 80, 64], 18, "pong"), ([4, 80, 64], 6, "breakout")],
    ids=["other-frames", "other-actions", "other-game"],
)
def test_a_model_that_does_not_fit_the_env_is_one_line_before_any_game(
    shape, actions, game, cli_env, tmp_path
):
    # once a traceback (mat1 and mat2 shapes), an 18-action model playing 6-action Pong, or a
    # Pong model playing Breakout until a time-out
    meta = {"study": "other", "game": game}
    folder = hand_made_model(tmp_path / "model", shape=tuple(shape), actions=actions, meta=meta)
    out = run(["evaluate", str(folder), "--games", "1"], cli_env, tmp_path, timeout=120)
    one_line_error(out, "cannot play model")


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


@pytest.mark.slow  # a report command each (~11 CPU-s); the evaluate test stays fast-tier
@pytest.mark.parametrize(
    "make", [old_format_model, new_format_model, foreign_loader_model, pickled_python_model]
)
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

    from pongexp.agent.nets import ExportedPolicy, QNetwork
    from pongexp.config import make_config
    from pongexp.tracking.policy_files import WEIGHTS_FILE
    from pongexp.tracking.policy_load import load_policy
    from pongexp.tracking.registry import log_policy
    from pongexp.tracking.run import RunTracker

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
    from pongexp.tracking.store import TrackingError, _artifact_root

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


# --- 4. checkpoint pointers -------------------------------------------------------------------
def _cue_cfg(episodes: int = 4):
    from envs import bookkeeping_config

    return bookkeeping_config("ckpt", episodes)


def _train(cfg, uri):
    from envs import CueEnv

    from pongexp.runner import Runner
    from pongexp.tracking.run import RunTracker

    return Runner(cfg, RunTracker(cfg, uri), env=CueEnv(2), progress=False).run()


@pytest.fixture
def interrupted_run(store, tmp_path):
    """A run with checkpoints that stopped before its end (status FAILED, as after a crash):
    (config, client, run id, checkpoints folder)."""
    from mlflow.tracking import MlflowClient

    cfg = _cue_cfg()
    res = _train(cfg, store)
    c = MlflowClient(store, store)
    c.update_run(res.run_id, status="FAILED")
    folder = next(tmp_path.glob("mlartifacts/**/checkpoints"))
    return cfg, c, res.run_id, folder


def _episodes_logged(c, run_id) -> list[int]:
    return sorted(m.step for m in c.get_metric_history(run_id, "episode_reward"))


POINTERS = {
    "garbage": (b"\x00\xffnot json{", "not valid JSON"),
    "empty": (b"", "not valid JSON"),
    "a list": (b"[1, 2]", "not a JSON object"),
    "a missing file": (
        json.dumps({"file": "ckpt-000099.pt", "sha256": "0" * 64}).encode(),
        "does not hold",
    ),
    "a path outside": (
        json.dumps({"file": "../../../../etc/hostname", "sha256": "0" * 64}).encode(),
        "is not a checkpoint name",
    ),
}


@pytest.mark.parametrize("case", list(POINTERS))
def test_bad_checkpoint_pointer_is_one_line_and_the_run_is_kept(case, interrupted_run):
    from pongexp.tracking.checkpoint import CheckpointError

    cfg, c, run_id, folder = interrupted_run
    content, needle = POINTERS[case]
    (folder / "latest.json").write_bytes(content)
    logged = _episodes_logged(c, run_id)
    with pytest.raises(CheckpointError, match=needle) as err:
        _train(cfg, c.tracking_uri)
    assert "\n" not in str(err.value)
    assert c.get_run(run_id).info.status == "FAILED"  # left as it was, not restarted
    assert _episodes_logged(c, run_id) == logged == [0, 1, 2, 3]
    assert (folder / "latest.json").read_bytes() == content


def test_pointer_to_a_valid_checkpoint_outside_the_run_is_not_read(interrupted_run, tmp_path):
    """A pointer naming a real, matching checkpoint outside the run's checkpoints folder
    (``../``): the old loader would have resumed from it; it is refused unread."""
    from pongexp.tracking.checkpoint import CheckpointError

    cfg, c, run_id, folder = interrupted_run
    real = next(folder.glob("ckpt-*.pt"))
    outside = tmp_path / "outside.pt"
    outside.write_bytes(real.read_bytes())
    rel = os.path.relpath(outside, folder)
    pointer = {"file": rel, "sha256": hashlib.sha256(outside.read_bytes()).hexdigest()}
    (folder / "latest.json").write_text(json.dumps(pointer))
    with pytest.raises(CheckpointError, match="is not a checkpoint name"):
        _train(cfg, c.tracking_uri)
    assert c.get_run(run_id).info.status == "FAILED"


def _rewrite_checkpoint(folder, change) -> None:
    """Change the run's latest checkpoint in place (``change(data)``), its pointer's checksum
    with it, as another tool or an older version could have written it."""
    ckpt = next(folder.glob("ckpt-*.pt"))
    data = torch.load(ckpt, weights_only=True)
    change(data)
    torch.save(data, ckpt)
    pointer = json.loads((folder / "latest.json").read_text())
    pointer["sha256"] = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    (folder / "latest.json").write_text(json.dumps(pointer))


@pytest.mark.parametrize(
    "part, needle",
    [
        (("replay",), "has no 'replay'"),
        (("counters", "steps"), "counters.steps"),
        (("evals",), "has no 'evals'"),  # optional only in version 1
    ],
)
def test_checkpoint_without_replay_is_one_line(part, needle, interrupted_run):
    """A checkpoint with a valid pointer and checksum that lacks part of the training state
    (written by another tool, or crafted) is refused before anything is restored."""
    from pongexp.tracking.checkpoint import CheckpointError

    cfg, c, run_id, folder = interrupted_run

    def remove(data):
        holder = data
        for key in part[:-1]:
            holder = holder[key]
        del holder[part[-1]]

    _rewrite_checkpoint(folder, remove)
    with pytest.raises(CheckpointError, match=needle) as err:
        _train(cfg, c.tracking_uri)
    assert "\n" not in str(err.value)
    assert c.get_run(run_id).info.status == "FAILED"


def test_a_version_1_checkpoint_without_best_or_evals_still_resumes(store, tmp_path):
    """Checkpoints written before the schema followed the training state (version 1) could
    lack the best snapshot and the evaluations: such a run resumes and finishes."""
    from envs import CueEnv
    from mlflow.tracking import MlflowClient

    from pongexp.agent.state import TrainingState
    from pongexp.runner import Runner
    from pongexp.tracking.run import RunTracker

    cfg = _cue_cfg(episodes=6)

    def interrupt(i, rewards):
        if i == 4:  # after the checkpoint of 4 episodes
            raise KeyboardInterrupt

    tracker = RunTracker(cfg, store)
    hooks = Hooks(on_episode=interrupt)
    with pytest.raises(KeyboardInterrupt):
        Runner(cfg, tracker, env=CueEnv(2), progress=False, callbacks=[hooks]).run()
    folder = next(tmp_path.glob("mlartifacts/**/checkpoints"))

    def as_version_1(data):
        assert data["version"] == 2 and set(TrainingState.__dataclass_fields__) <= set(data)
        data["version"] = 1
        del data["best"], data["evals"]

    _rewrite_checkpoint(folder, as_version_1)
    res = _train(cfg, store)
    assert res.resumed_from == 4 and res.episodes == 6 and res.status == "finished"
    assert MlflowClient(store, store).get_run(res.run_id).info.status == "FINISHED"


def test_store_error_while_reading_the_pointer_fails_instead_of_restarting(interrupted_run):
    """The artifact store cannot read latest.json (here a dangling link in the artifact
    folder; over HTTP, a server that stopped answering): the command fails, the run keeps
    its episodes and status, and nothing restarts at episode 0."""
    from pongexp.tracking.store import TrackingError

    cfg, c, run_id, folder = interrupted_run
    (folder / "latest.json").unlink()
    (folder / "latest.json").symlink_to(folder / "gone" / "latest.json")
    with pytest.raises(TrackingError, match="cannot read") as err:
        _train(cfg, c.tracking_uri)
    assert "\n" not in str(err.value)
    assert c.get_run(run_id).info.status == "FAILED"
    assert _episodes_logged(c, run_id) == [0, 1, 2, 3]


def test_only_a_run_without_checkpoint_starts_from_episode_0(store):
    from envs import CueEnv
    from mlflow.tracking import MlflowClient

    from pongexp.runner import Runner
    from pongexp.tracking.run import RunTracker

    def interrupt(i, rewards):
        raise KeyboardInterrupt  # the first episode ends: interrupted before any checkpoint

    cfg = _cue_cfg()
    tracker = RunTracker(cfg, store)
    with pytest.raises(KeyboardInterrupt):
        Runner(
            cfg, tracker, env=CueEnv(2), progress=False, callbacks=[Hooks(on_episode=interrupt)]
        ).run()
    run_id, c = tracker.run_id, MlflowClient(store, store)
    assert c.get_run(run_id).info.status == "KILLED"
    res = _train(cfg, store)
    assert res.run_id == run_id and res.resumed_from is None and res.episodes == 4
    assert c.get_run(run_id).info.status == "FINISHED"


def test_resume_from_a_good_checkpoint_still_works(interrupted_run):
    cfg, c, run_id, folder = interrupted_run
    res = _train(cfg, c.tracking_uri)
    assert res.run_id == run_id and res.resumed_from == 4


def test_evaluate_of_a_hostile_checkpoint_runs_no_code(interrupted_run, cli_env, tmp_path):
    """``pongexp evaluate runs:/ID`` reads a run's latest checkpoint: one whose pointer and
    checksum are right but whose file is a hostile pickle is refused in one line, unrun."""
    cfg, c, run_id, folder = interrupted_run
    marker = tmp_path / "PWNED"
    ckpt = next(folder.glob("ckpt-*.pt"))
    hostile_pickle(ckpt, marker)
    pointer = json.loads((folder / "latest.json").read_text())
    pointer.update(file=ckpt.name, sha256=hashlib.sha256(ckpt.read_bytes()).hexdigest())
    (folder / "latest.json").write_text(json.dumps(pointer))
    out = run(["evaluate", f"runs:/{run_id}", "--games", "1"], cli_env, tmp_path)
    one_line_error(out, "is corrupted")
    assert not marker.exists()


@pytest.mark.slow  # two evaluate commands on a store (~15 CPU-s)
def test_evaluate_of_a_run_without_checkpoint_or_of_no_run_is_one_line(store, cli_env, tmp_path):
    from mlflow.tracking import MlflowClient

    c = MlflowClient(store, store)
    r = c.create_run(c.create_experiment("bare"))
    out = run(["evaluate", f"runs:/{r.info.run_id}", "--games", "1"], cli_env, tmp_path)
    one_line_error(out, "has no checkpoint yet")
    out = run(["evaluate", f"runs:/{'0' * 32}", "--games", "1"], cli_env, tmp_path)
    one_line_error(out, "cannot load model")


# --- 5. values that pass each field's check but cannot run -----------------------------------
@pytest.mark.parametrize(
    "setting, needle",
    [
        ("lr=nan", "lr: nan is not a finite number"),
        ("gamma=nan", "gamma: nan is not a finite number"),
        ("stop_reward=nan", "stop_reward: nan"),
        ("replay_size=1000000000000", "replay_size"),
        ("seed=100000000000000000000", "seed"),
        ('game="nosuchgame"', "game: 'nosuchgame' is not an ALE game"),
        ("replay_size=16", "below batch_size"),
    ],
)
def test_value_that_cannot_run_is_one_line_before_any_work(setting, needle, cli_env, tmp_path):
    out = run(["train", "--study", DEMO, "-q", "--set", setting], cli_env, tmp_path)
    one_line_error(out, needle)
    assert not (tmp_path / "mlartifacts").exists()  # refused before the run was created


def test_infinite_stop_reward_still_means_no_target():
    from pongexp.config import make_config

    assert make_config({"stop_reward": float("inf")}).stop_reward == float("inf")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_gpu_is_one_line_before_any_work(cli_env, tmp_path):
    out = run(["train", "--study", DEMO, "-q", "--set", 'device="cuda"'], cli_env, tmp_path)
    one_line_error(out, "device: cuda requested but torch sees no GPU")
    assert not (tmp_path / "mlartifacts").exists()


def test_replay_larger_than_memory_is_one_line_before_any_work(cli_env, tmp_path):
    from pongexp.config import make_config
    from pongexp.preflight import available_memory, replay_bytes

    size = 40_000_000
    have = available_memory()
    if have is None or replay_bytes(make_config({"replay_size": size})) <= have:
        pytest.skip("this machine has the memory for it")
    out = run(["train", "--study", DEMO, "-q", "--set", f"replay_size={size}"], cli_env, tmp_path)
    one_line_error(out, "GiB available")
    assert not (tmp_path / "mlartifacts").exists()


# --- 6. malformed study files -----------------------------------------------------------------
STUDY_FILES = {
    "not UTF-8": (b'[study]\nname = "caf\xe9"\n', "is not UTF-8 text"),
    "study is a string": (b'study = "str"\n', "study: expected a table"),
    "run is a number": (b"run = 5\n", "run: expected a table"),
    "tune is a string": (b'tune = "yes"\n', "tune: expected a table"),
    "empty": (b"", "is empty"),
    "only comments": (b"# nothing\n", "is empty"),
    "a quote in the name": (b'[study]\nname = "it\'s"\n', "study.name"),
}


@pytest.mark.parametrize("case", list(STUDY_FILES))
def test_malformed_study_file_is_one_line(case, tmp_path):
    from pongexp.config import ConfigError, load_study

    content, needle = STUDY_FILES[case]
    p = tmp_path / "s.toml"
    p.write_bytes(content)
    with pytest.raises(ConfigError, match=needle) as err:
        load_study(p)
    assert "\n" not in str(err.value)


def test_study_file_that_is_a_folder_says_so(cli_env, tmp_path):
    (tmp_path / "d.toml").mkdir()
    out = run(["train", "--study", "d.toml", "-q"], cli_env, tmp_path)
    one_line_error(out, "is a folder")


def test_empty_study_file_does_not_train_the_defaults(cli_env, tmp_path):
    (tmp_path / "e.toml").write_text("")
    out = run(["train", "--study", "e.toml", "-q"], cli_env, tmp_path)
    one_line_error(out, "is empty")
    assert not (tmp_path / "mlartifacts").exists()


def test_tune_enqueue_that_is_not_a_list_is_one_line(tmp_path):
    from pongexp.config import ConfigError, load_study
    from pongexp.tune.run import parse_tune_table

    p = tmp_path / "t.toml"
    p.write_text("[tune]\nenqueue = 5\n[tune.space]\nlr = { low = 1e-5, high = 1e-3 }\n")
    with pytest.raises(ConfigError, match="tune.enqueue: expected a list"):
        parse_tune_table(load_study(p))


SPACES = {
    "step nan": ("lr = { low = 1e-5, high = 1e-3, step = nan }", "tune.space.lr.step"),
    "step inf": ("lr = { low = 1e-5, high = 1e-3, step = inf }", "tune.space.lr.step"),
    "low -inf": ("lr = { low = -inf, high = 1e-3 }", "tune.space.lr.low"),
    "high nan": ("lr = { low = 1e-5, high = nan }", "tune.space.lr.high"),
    "low a bool": ("lr = { low = true, high = 1e-3 }", "tune.space.lr.low"),
    "int step a float": ("batch_size = { low = 16, high = 64, step = 1.5 }", "step"),
}


@pytest.mark.parametrize("case", list(SPACES))
def test_a_search_space_bound_that_is_not_a_finite_number_is_one_line(case, tmp_path):
    from pongexp.config import ConfigError, load_study
    from pongexp.tune.run import parse_tune_table

    line, needle = SPACES[case]
    p = tmp_path / "t.toml"
    p.write_text(f"[tune]\n[tune.space]\n{line}\n")
    with pytest.raises(ConfigError, match=needle) as err:
        parse_tune_table(load_study(p))
    assert "\n" not in str(err.value)


def test_tune_with_a_quote_in_the_study_name_is_one_line(cli_env, tmp_path):
    p = tmp_path / "q.toml"
    p.write_text(
        '[study]\nname = "o\'brien"\n[tune]\n[tune.space]\nlr = { low = 1e-5, high = 1e-3 }\n'
    )
    out = run(["tune", str(p), "--storage", f"journal:{tmp_path / 'j.log'}"], cli_env, tmp_path)
    one_line_error(out, "study.name")
    assert not (tmp_path / "j.log").exists()


# --- 7. workers and the grid's status ---------------------------------------------------------
def _queue_a_grid(journal: Path) -> None:
    import optuna

    from pongexp.campaign.grid import queue_name
    from pongexp.campaign.storage import open_storage

    optuna.create_study(study_name=queue_name("real"), storage=open_storage(f"journal:{journal}"))


def test_worker_for_a_study_never_queued_is_one_line(cli_env, tmp_path):
    journal = tmp_path / "q.journal"
    _queue_a_grid(journal)
    before = journal.read_bytes()
    out = run(["worker", "--study", "typo", "--storage", f"journal:{journal}"], cli_env, tmp_path)
    one_line_error(out, "no grid named 'typo'")
    assert journal.read_bytes() == before  # no empty queue was created


def test_worker_with_negative_threads_is_one_line(cli_env, tmp_path):
    journal = tmp_path / "q.journal"
    _queue_a_grid(journal)
    args = ["worker", "--study", "real", "--storage", f"journal:{journal}", "--threads", "-5"]
    one_line_error(run(args, cli_env, tmp_path), "--threads")


def test_grid_status_reads_the_storage_without_writing(cli_env, tmp_path):
    study = tmp_path / "real.toml"
    study.write_text('[study]\nname = "real"\n[grid]\nseed = [0, 1]\n')
    missing = tmp_path / "none.journal"
    out = run(
        ["grid", str(study), "--status", "--storage", f"journal:{missing}"], cli_env, tmp_path
    )
    one_line_error(out, "does not exist")
    assert not missing.exists()
    journal = tmp_path / "q.journal"
    _queue_a_grid(journal)
    before = (journal.read_bytes(), journal.stat().st_mtime_ns)
    out = run(
        ["grid", str(study), "--status", "--storage", f"journal:{journal}"], cli_env, tmp_path
    )
    assert out.returncode == 0, out.stderr
    assert "cells: 0 done" in out.stdout
    assert (journal.read_bytes(), journal.stat().st_mtime_ns) == before


# --- 8. failures that used to come late or slowly ---------------------------------------------
@pytest.mark.parametrize(
    "uri, needle",
    [
        ("sqlite:///no/such/folder/mlflow.db", "does not exist"),
        ("sqlite:///{tmp}/junk.db", "not a usable SQLite database"),
        ("sqlite:///{tmp}", "is a folder"),
        ("http://127.0.0.1:9", "not reachable"),
    ],
)
def test_unusable_store_fails_in_seconds(uri, needle, cli_env, tmp_path):
    (tmp_path / "junk.db").write_bytes(b"this is not a database" * 100)
    uri = uri.format(tmp=tmp_path)
    t0 = time.monotonic()
    out = run(["train", "--study", DEMO, "-q", "--tracking-uri", uri], cli_env, tmp_path)
    one_line_error(out, needle)
    assert time.monotonic() - t0 < 90  # it used to take 105 s (sqlite) to 250 s (http)


def test_evaluate_on_an_unreachable_store_fails_in_seconds(cli_env, tmp_path):
    t0 = time.monotonic()
    args = ["evaluate", "models:/pong-dqn-none/1", "--tracking-uri", "http://127.0.0.1:9"]
    one_line_error(run(args, cli_env, tmp_path), "not reachable")
    assert time.monotonic() - t0 < 90


def test_gif_into_a_missing_folder_fails_before_any_game(cli_env, tmp_path):
    out = run(
        ["evaluate", "models:/pong-dqn-none/1", "--gif", "missing/dir/x.gif"], cli_env, tmp_path
    )
    one_line_error(out, "--gif 'missing/dir/x.gif': folder 'missing/dir' does not exist")


def test_disk_full_during_a_checkpoint_is_one_line_and_keeps_the_last(small_disk):
    from envs import CueEnv
    from mlflow.tracking import MlflowClient

    from pongexp.runner import Runner
    from pongexp.tracking.run import RunTracker
    from pongexp.tracking.store import TrackingError

    uri = f"sqlite:///{small_disk.path / 'mlflow.db'}"
    cfg = _cue_cfg(episodes=8)

    def interrupt(i, rewards):
        if i == 3:  # the 4th episode ends: interrupted before its checkpoint
            raise KeyboardInterrupt

    tracker = RunTracker(cfg, uri)
    with pytest.raises(KeyboardInterrupt):
        Runner(
            cfg, tracker, env=CueEnv(2), progress=False, callbacks=[Hooks(on_episode=interrupt)]
        ).run()
    folder = next(small_disk.path.glob("mlartifacts/**/checkpoints"))
    kept = {f.name: f.read_bytes() for f in folder.iterdir()}
    assert json.loads(kept["latest.json"])["episodes"] == 3
    small_disk.fill(leave=256 * 1024)  # room for the database, not for a checkpoint
    with pytest.raises(TrackingError, match="cannot write checkpoint ckpt-000004.pt") as err:
        _train(cfg, uri)
    assert "\n" not in str(err.value)
    for name, data in kept.items():  # the last good checkpoint and its pointer are intact
        assert (folder / name).read_bytes() == data
    assert _episodes_logged(MlflowClient(uri, uri), tracker.run_id) == [0, 1, 2]


@pytest.mark.slow  # a grid worker process
def test_a_cell_that_cannot_run_fails_the_worker_and_status_says_why(cli_env, tmp_path):
    """A queued cell whose config is refused (here a seed queued before today's bound): the
    worker exits non-zero and ``grid --status`` shows the reason."""
    from pongexp.campaign.grid import open_queue
    from pongexp.campaign.workqueue import enqueue_missing
    from pongexp.config import load_study

    study = tmp_path / "real.toml"
    study.write_text('[study]\nname = "real"\n[grid]\nseed = [0]\n')
    storage = f"journal:{tmp_path / 'q.journal'}"
    cell = load_study(study).cells()[0]
    config = {**cell.__dict__, "seed": 10**6}
    enqueue_missing(open_queue(storage, "real"), [(cell.cell_key, cell.run_name, config)])
    out = run(["worker", "--study", "real", "--storage", storage], cli_env, tmp_path)
    one_line_error(out, "1 of 1 cell(s) failed, first dqn-none-s0: ConfigError: seed")
    out = run(["grid", str(study), "--status", "--storage", storage], cli_env, tmp_path)
    assert out.returncode == 0 and "failed" in out.stdout and "ConfigError: seed" in out.stdout
