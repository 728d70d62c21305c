"""Trained policies in and out of the MLflow Model Registry, without pickled code.

A registered model is an MLflow model of the custom flavor ``pongexp`` (its files:
``policy_files``), logged and registered through the run's client. Loading rebuilds
``pongexp.nets.QNetwork`` from ``policy.json``, loads the weights into it and wraps it in
``ExportedPolicy``: ``policy(obs, h, c) -> (q, h, c)``. Models of the earlier TorchScript
format (an MLflow ``pytorch`` flavor, ``data/model.pth``) are refused: loading them unpickles
the file.
"""

from __future__ import annotations

import copy
import logging
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from pongexp.agent.nets import ExportedPolicy, QNetwork
from pongexp.config import ConfigError
from pongexp.tracking.policy_files import (
    FLAVOR_NAME,
    MAX_POLICY_BYTES,
    MLMODEL_FILE,
    POLICY_FILE,
    WEIGHTS_FILE,
    ModelLoadError,
    check_mlmodel,
    check_policy,
    load_weights,
    net_from_state,
    save_model,
    write_mlmodel,
)
from pongexp.tracking.pyfunc import FLAVOR_NAME as PYFUNC_FLAVOR
from pongexp.tracking.pyfunc import input_example
from pongexp.tracking.store import (
    TrackingError,
    first_line,
    mlflow_client,
    quiet_mlflow,
    resolve_uri,
)
from pongexp.tracking.store_setup import init_store
from pongexp.tracking.untrusted import read_yaml

log = logging.getLogger(__name__)


def policy_meta(cfg, frame_shape: tuple[int, int], n_actions: int) -> dict[str, Any]:
    """What a registered policy records of its run: the method, the env settings its inputs
    depend on, the study and the seed."""
    return {
        "algorithm": cfg.algorithm,
        "memory": cfg.memory,
        "obs_shape": [cfg.frame_stack, *frame_shape],
        "n_actions": n_actions,
        "game": cfg.game,
        "frame_skip": cfg.frame_skip,
        "repeat_action_probability": cfg.repeat_action_probability,
        "max_episode_frames": cfg.max_episode_frames,
        "study": cfg.study,
        "seed": cfg.seed,
    }


def log_policy(tracker, net: QNetwork, meta: dict[str, Any]) -> str:
    """Log ``net`` as the model of the tracker's run and register it as a version of
    ``pong-{algorithm}-{memory}``, tagged with the cell (study, seed, ...) and the run id;
    returns the version number. A run registers once: a version of the run that exists (made
    before a crash) is returned as it is. Only the tracker's client is used (no global state)."""
    from mlflow.entities import LoggedModelOutput

    from pongexp.tracking.run import cell_tags

    client, run_id = tracker.client, tracker.run_id
    name = tracker.cfg.registered_model_name
    for version in client.search_model_versions(f"name = '{name}'"):
        if version.run_id == run_id:
            return version.version
    logged = client.create_logged_model(
        tracker.exp_id, name="model", source_run_id=run_id, model_type=FLAVOR_NAME
    )
    client.log_outputs(run_id, [LoggedModelOutput(logged.model_id, step=0)])
    with tempfile.TemporaryDirectory() as tmp:
        cpu = copy.deepcopy(net).cpu().float().eval()
        save_model(str(Path(tmp) / "model"), logged_mlmodel(logged, run_id, meta), cpu, meta)
        client.log_model_artifacts(logged.model_id, str(Path(tmp) / "model"))
    return register_version(
        client, name, logged, run_id, {**cell_tags(tracker.cfg), "pongexp.run_id": run_id}
    )


def logged_mlmodel(logged, run_id: str, meta: dict[str, Any]):
    """The ``mlflow.models.Model`` of the logged model ``logged`` of run ``run_id``."""
    from mlflow.models import Model

    return Model(
        artifact_path=logged.artifact_location,
        model_uuid=logged.model_id,
        run_id=run_id,
        metadata=meta,
        model_id=logged.model_id,
    )


def complete_model(path: Path, logged, run_id: str) -> None:
    """Make the checked policy folder ``path`` (``policy.json``, ``weights.pt`` and an
    ``MLmodel`` of the pongexp flavor, as an archive holds it) a model MLflow loads as
    ``python_function``: an ``MLmodel`` written before that flavor is written anew (for the
    logged model ``logged`` of run ``run_id``); one with it is kept as it is and gets back its
    input example, which an archive leaves out (blank observations, made from ``policy.json``)."""
    from mlflow.models import Model
    from mlflow.models.utils import _save_example

    policy = check_policy(str(path), path / POLICY_FILE)
    check_mlmodel(str(path), path / MLMODEL_FILE)
    spec = read_yaml(path / MLMODEL_FILE, str(path), MAX_POLICY_BYTES, ModelLoadError)
    if PYFUNC_FLAVOR in spec["flavors"]:
        _save_example(Model(), input_example(policy), str(path))
    else:
        write_mlmodel(path, logged_mlmodel(logged, run_id, policy.get("meta", {})))


def register_version(client, name: str, logged, run_id: str, tags: dict[str, str]) -> str:
    """Register the logged model ``logged`` of run ``run_id`` as a new version of ``name``
    (created if missing) with ``tags``; returns the version number."""
    from mlflow.exceptions import MlflowException

    try:
        client.create_registered_model(name)
    except MlflowException as e:
        if e.error_code not in ("RESOURCE_ALREADY_EXISTS", "ALREADY_EXISTS"):
            raise
    version = client.create_model_version(  # the source is the model's artifact location:
        name,  # a `models:/m-ID` source makes MLflow look it up on the global tracking URI
        logged.artifact_location,
        run_id=run_id,
        tags=tags,
        await_creation_for=60,
        model_id=logged.model_id,
    )
    return str(version.version)


def find_study_models(client, study: str, methods: list[tuple[str, str]]) -> list[tuple]:
    """(method, model version) for every registered version of ``pong-{algorithm}-{memory}``
    tagged with ``study``, for each method in ``methods``."""
    out = []
    for algorithm, memory in methods:
        name = f"pong-{algorithm}-{memory}"
        for version in client.search_model_versions(f"name = '{name}'"):
            if version.tags.get("pongexp.study") == study:
                out.append(((algorithm, memory), version))
    return out


# --- reading -----------------------------------------------------------------------------------
@dataclass
class Policy:
    """A loaded policy: ``module(obs, h, c) -> (q, h, c)`` plus its metadata."""

    module: ExportedPolicy
    meta: dict[str, Any]

    @property
    def recurrent(self) -> bool:
        return self.meta.get("memory") == "lstm"


def _is_local(model_uri: str) -> bool:
    return not re.match(r"^[A-Za-z][A-Za-z0-9+.-]*:", model_uri)


def _source(model_uri: str, tracking_uri: str) -> str:
    """Where the files of ``model_uri`` are: a ``models:`` URI (version, alias, logged model)
    resolved through a client on ``tracking_uri`` (MLflow's own resolution would read the
    global registry URI); any other URI as it is."""
    if not model_uri.startswith("models:"):
        return model_uri
    from mlflow.store.artifact.models_artifact_repo import ModelsArtifactRepository
    from mlflow.store.artifact.utils.models import get_model_name_and_version

    base, inner = ModelsArtifactRepository.split_models_uri(model_uri)
    client = mlflow_client(tracking_uri)
    try:
        found = get_model_name_and_version(client, base)
        if len(found) == 1:  # models:/m-ID, a logged model
            root = client.get_logged_model(found[0]).artifact_location
        else:
            root = client.get_model_version_download_uri(*found)
    except Exception as e:  # noqa: BLE001 - no such model or version, unreachable store
        raise ModelLoadError(f"cannot load model {model_uri!r}: {first_line(e)}") from None
    return f"{root.rstrip('/')}/{inner}" if inner else root


def _fetch(model_uri: str, source: str, name: str, dst: str, tracking_uri: str) -> Path:
    """One file of the model at ``source``, as a local path (downloaded unless the model is a
    folder); ``model_uri`` names it in errors."""
    if _is_local(source):
        if not Path(source).is_dir():
            raise ModelLoadError(f"cannot load model {model_uri!r}: no such model folder")
        return Path(source) / name
    import mlflow.artifacts

    def download(file: str) -> Path:
        uri = f"{source.rstrip('/')}/{file}"
        got = mlflow.artifacts.download_artifacts(
            artifact_uri=uri, dst_path=dst, tracking_uri=tracking_uri, registry_uri=tracking_uri
        )
        return Path(got)

    try:
        return download(name)
    except Exception as e:  # noqa: BLE001 - not found, unreachable store
        if name == POLICY_FILE:
            try:  # the model exists but is not ours: say so
                download("MLmodel")
            except Exception:  # noqa: BLE001
                raise ModelLoadError(f"cannot load model {model_uri!r}: {first_line(e)}") from None
            return Path(dst) / POLICY_FILE  # absent: reported by the caller
        raise ModelLoadError(f"cannot load model {model_uri!r}: {first_line(e)}") from None


def _fetch_mlmodel(model_uri: str, source: str, dst: str, tracking_uri: str) -> Path | None:
    """The model's ``MLmodel`` as a local path, or None if it has none (a bare policy folder:
    MLflow cannot load it either)."""
    try:
        path = _fetch(model_uri, source, MLMODEL_FILE, dst, tracking_uri)
    except ModelLoadError:
        return None
    return path if path.is_file() else None


# the run params a checkpoint's policy needs: its network's shape and the env it played
CHECKPOINT_KEYS = (
    "study",
    "algorithm",
    "memory",
    "seed",
    "game",
    "frame_skip",
    "repeat_action_probability",
    "max_episode_frames",
    "frame_stack",
)
RUN_ONLY = re.compile(r"runs:/([0-9a-f]{32})/?")


def _checkpoint_policy(model_uri: str, run_id: str, uri: str) -> Policy:
    """The online net of run ``run_id``'s latest checkpoint (a stopped or unfinished run), its
    metadata from the run's params plus ``checkpoint_steps`` and ``checkpoint_episodes``."""
    from pongexp.agent.env import PongVecEnv
    from pongexp.config import config_from_params
    from pongexp.tracking import checkpoint

    bad = f"cannot load model {model_uri!r}"
    client = mlflow_client(uri)
    try:
        params = client.get_run(run_id).data.params
    except Exception as e:  # noqa: BLE001 - no such run, unreachable store
        raise ModelLoadError(f"{bad}: {first_line(e)}") from None
    try:
        cfg = config_from_params(params, CHECKPOINT_KEYS)
        state = checkpoint.load(client, run_id)
    except (ConfigError, checkpoint.CheckpointError, TrackingError) as e:
        raise ModelLoadError(f"{bad}: {e}") from None
    if state is None:
        raise ModelLoadError(f"{bad}: run {run_id} has no checkpoint yet")
    weights = state["net"]
    head = weights.get("head.2.weight")
    if not isinstance(head, torch.Tensor) or head.dim() != 2 or not 1 <= head.shape[0] <= 18:
        raise ModelLoadError(f"{bad}: its checkpoint's net has no Q head")
    n_actions = int(head.shape[0])
    obs_shape = (cfg.frame_stack, *PongVecEnv.frame_shape)
    net = net_from_state(bad, "its checkpoint's net", weights, obs_shape, n_actions, cfg.memory)
    counters = state["counters"]
    meta = {
        **policy_meta(cfg, PongVecEnv.frame_shape, n_actions),
        "checkpoint_steps": int(counters["steps"]),
        "checkpoint_episodes": int(counters["episodes"]),
    }
    return Policy(ExportedPolicy(net).eval(), meta)


def load_policy(model_uri: str, tracking_uri: str | None = None) -> Policy:
    """Load ``models:/NAME/VERSION`` (or ``models:/NAME@ALIAS``), ``runs:/ID/model`` or a
    local policy folder as a Policy; ``runs:/ID`` alone is the online net of that run's latest
    checkpoint (a stopped or unfinished run). Nothing in the files is unpickled as code; any
    problem is a one-line ModelLoadError."""
    quiet_mlflow()
    uri = resolve_uri(tracking_uri)
    if not _is_local(model_uri) and not model_uri.startswith(("models:", "runs:", "file:")):
        # another scheme's artifact repository (dbfs:, s3:, ...) reads MLflow's global
        # tracking URI, and would create ./mlflow.db before failing
        raise ModelLoadError(
            f"cannot load model {model_uri!r}: give models:/NAME/VERSION, models:/NAME@ALIAS, "
            "runs:/ID[/PATH], file:///FOLDER or a model folder"
        )
    if not _is_local(model_uri) and model_uri.startswith(("models:", "runs:")):
        try:  # an unusable store fails in seconds here, not after MLflow's retries
            init_store(uri)
        except TrackingError as e:
            raise ModelLoadError(f"cannot load model {model_uri!r}: {e}") from None
    if run := RUN_ONLY.fullmatch(model_uri):
        return _checkpoint_policy(model_uri, run[1], uri)
    return _policy_at(model_uri, _source(model_uri, uri), uri)


def load_policy_folder(path: str) -> Policy:
    """The policy in the local model folder ``path``, as ``load_policy`` loads it, leaving
    MLflow's settings (logging, warnings) as they are: the pyfunc flavor's loader."""
    if not _is_local(path):
        raise ModelLoadError(f"cannot load model {path!r}: not a local model folder")
    return _policy_at(path, path, "")


def _policy_at(model_uri: str, source: str, uri: str) -> Policy:
    """The policy whose files are at ``source`` (a folder, or artifacts on store ``uri``),
    checked in this order: ``policy.json``, ``MLmodel``, then the weights."""
    with tempfile.TemporaryDirectory() as tmp:
        policy = check_policy(model_uri, _fetch(model_uri, source, POLICY_FILE, tmp, uri))
        check_mlmodel(model_uri, _fetch_mlmodel(model_uri, source, tmp, uri))
        net = load_weights(model_uri, _fetch(model_uri, source, WEIGHTS_FILE, tmp, uri), policy)
    meta = {
        **policy.get("meta", {}),
        "memory": policy["memory"],
        "obs_shape": policy["obs_shape"],
        "n_actions": policy["n_actions"],
    }
    return Policy(ExportedPolicy(net).eval(), meta)
