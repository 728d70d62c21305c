"""Trained policies into the MLflow Model Registry, and a study's registered models found.

A registered model is an MLflow model of the custom flavor ``pongexp`` (its files:
``policy_files``), logged and registered through the run's client, without pickled code.
Loading one is ``policy_load``'s.
"""

from __future__ import annotations

import copy
import tempfile
from pathlib import Path
from typing import Any

from pongexp.agent.nets import QNetwork
from pongexp.tracking.policy_files import (
    FLAVOR_NAME,
    MAX_POLICY_BYTES,
    MLMODEL_FILE,
    POLICY_FILE,
    ModelLoadError,
    check_mlmodel,
    check_policy,
    save_model,
    write_mlmodel,
)
from pongexp.tracking.pyfunc import FLAVOR_NAME as PYFUNC_FLAVOR
from pongexp.tracking.pyfunc import input_example
from pongexp.tracking.untrusted import read_yaml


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
