"""Trained policies loaded from a store or a folder, without pickled code.

A policy is a model of the ``pongexp`` flavor (its files: ``policy_files``): loading fetches
its files (from the registry, a run, a logged model or a local folder), checks them, rebuilds
``pongexp.nets.QNetwork`` from ``policy.json``, loads the weights into it and wraps it in
``ExportedPolicy``: ``policy(obs, h, c) -> (q, h, c)``. Models of the earlier TorchScript
format (an MLflow ``pytorch`` flavor, ``data/model.pth``) are refused: loading them unpickles
the file. ``runs:/ID`` alone is the online net of that run's latest checkpoint.
"""

from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from pongexp.agent.nets import ExportedPolicy
from pongexp.config import ConfigError
from pongexp.tracking.policy_files import (
    MLMODEL_FILE,
    POLICY_FILE,
    WEIGHTS_FILE,
    ModelLoadError,
    check_mlmodel,
    check_policy,
    load_weights,
    net_from_state,
)
from pongexp.tracking.registry import policy_meta
from pongexp.tracking.store import (
    TrackingError,
    first_line,
    mlflow_client,
    quiet_mlflow,
    resolve_uri,
)
from pongexp.tracking.store_setup import init_store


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
