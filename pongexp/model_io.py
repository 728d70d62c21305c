"""Trained policies in and out of the MLflow Model Registry.

A policy is saved as a traced TorchScript ``ExportedPolicy`` (see nets.py): loading it needs
torch alone. Its metadata (memory, observation shape, env settings) travels in the MLmodel.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import torch

from pongexp.nets import HIDDEN, ExportedPolicy, QNetwork


class ModelLoadError(RuntimeError):
    """A model could not be found or loaded; the message is one line."""


def trace_policy(net: QNetwork) -> torch.jit.ScriptModule:
    """TorchScript of the one-step policy of ``net`` (a CPU copy, eval mode)."""
    import copy

    cpu = copy.deepcopy(net).cpu().eval()
    pol = ExportedPolicy(cpu).eval()
    obs = torch.zeros(2, *cpu.obs_shape, dtype=torch.uint8)
    h = torch.zeros(1, 2, HIDDEN)
    with torch.no_grad():
        return torch.jit.trace(pol, (obs, h, h.clone()), check_trace=False)


def log_policy(tracker, net: QNetwork, meta: dict[str, Any]) -> str:
    """Log ``net`` as the run's ``model`` and register it; returns the version number."""
    import mlflow
    import mlflow.pytorch

    cfg = tracker.cfg
    logging.getLogger("mlflow.pytorch").setLevel(logging.ERROR)  # TorchScript, not pickle
    mlflow.set_tracking_uri(tracker.uri)
    mlflow.set_registry_uri(tracker.uri)
    with mlflow.start_run(run_id=tracker.run_id):
        info = mlflow.pytorch.log_model(
            trace_policy(net),
            name="model",
            registered_model_name=cfg.registered_model_name,
            pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"],
            metadata=meta,
            await_registration_for=60,
            serialization_format="pickle",  # TorchScript is saved with torch.jit.save
        )
    version = str(info.registered_model_version)
    tags = {
        "pongexp.study": cfg.study,
        "pongexp.seed": str(cfg.seed),
        "pongexp.algorithm": cfg.algorithm,
        "pongexp.memory": cfg.memory,
        "pongexp.run_id": tracker.run_id,
        "pongexp.cell": cfg.cell_key,
    }
    for k, v in tags.items():
        tracker.c.set_model_version_tag(cfg.registered_model_name, version, k, v)
    return version


@dataclass
class Policy:
    """A loaded policy: ``module(obs, h, c) -> (q, h, c)`` plus its metadata."""

    module: torch.jit.ScriptModule
    meta: dict[str, Any]

    @property
    def recurrent(self) -> bool:
        return self.meta.get("memory") == "lstm"


def load_policy(model_uri: str, tracking_uri: str | None = None) -> Policy:
    """Load ``models:/NAME/VERSION`` (or ``runs:/ID/model``) as a Policy."""
    from pongexp.tracking import _quiet, resolve_uri

    _quiet()
    import mlflow
    import mlflow.pytorch
    from mlflow.models import Model

    uri = resolve_uri(tracking_uri)
    mlflow.set_tracking_uri(uri)
    mlflow.set_registry_uri(uri)
    try:
        module = mlflow.pytorch.load_model(model_uri, map_location="cpu")
        meta = Model.load(model_uri).metadata or {}
    except Exception as e:  # noqa: BLE001 - any failure is "cannot load"
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise ModelLoadError(f"cannot load model {model_uri!r}: {first[:200]}") from None
    return Policy(module.eval(), dict(meta))
