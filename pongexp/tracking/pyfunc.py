"""The ``python_function`` flavor of a registered policy: MLflow's own interface
(``mlflow.pyfunc.load_model``, ``mlflow models serve``) with code from pongexp and data from the
model folder, never a pickled ``python_model``.

A policy's ``MLmodel`` names this module as the flavor's ``loader_module``; MLflow calls
``_load_pyfunc(model folder)``, which loads the folder as ``policy_load.load_policy`` does (weights
read with ``torch.load(weights_only=True)``) and wraps it in ``PolicyModel``. Its input is a dict
of named arrays: ``obs`` uint8 [B, stack, H, W] (and with the LSTM ``h``, ``c`` float32
[B, 256], zeros at a game's start); its output ``q`` float32 [B, actions], ``action`` int64 [B]
(the greedy actions) and with the LSTM the next ``h``, ``c``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from pongexp.agent.nets import HIDDEN

FLAVOR_NAME = "python_function"
LOADER_MODULE = "pongexp.tracking.pyfunc"
# the keys of the flavor as ``add_to_model`` writes it here: no ``code`` (put on sys.path
# before the loader is imported), no ``data``, no ``python_model`` / ``cloudpickle_version``
PYFUNC_KEYS = frozenset({"loader_module", "python_version"})


def check_pyfunc_conf(flavors: Any, bad: str, error: type[Exception]) -> None:
    """Raise ``error`` (one line starting ``bad``) unless the ``python_function`` flavor in
    ``flavors`` (an MLmodel's, as YAML data) is absent or exactly the one this module writes:
    another loader module, code, or a pickled model would run code when MLflow loads it."""
    if not isinstance(flavors, dict):
        raise error(f"{bad}: its MLmodel has no flavors table")
    conf = flavors.get(FLAVOR_NAME)
    if conf is None:
        return
    if not isinstance(conf, dict):
        raise error(f"{bad}: its MLmodel's {FLAVOR_NAME} flavor is not a table")
    if "python_model" in conf or "cloudpickle_version" in conf:
        raise error(
            f"{bad}: its MLmodel carries a pickled python_model (refused: MLflow would "
            "unpickle it, running its code)"
        )
    loader = conf.get("loader_module")
    if loader != LOADER_MODULE:
        raise error(
            f"{bad}: its MLmodel names the loader module {str(loader)[:80]!r}, not "
            f"{LOADER_MODULE} (refused: MLflow would run its code)"
        )
    extra = sorted(str(k)[:40] for k in conf if k not in PYFUNC_KEYS)
    if extra:
        raise error(
            f"{bad}: its MLmodel's {FLAVOR_NAME} flavor has {', '.join(extra)} (refused: "
            "code or data that MLflow would load from the model)"
        )


def _specs(policy: dict[str, Any]) -> tuple[list, list]:
    """The input and output tensor specs of a policy's signature."""
    from mlflow.types import TensorSpec

    lstm = policy["memory"] == "lstm"
    state = [TensorSpec(np.dtype(np.float32), (-1, HIDDEN), k) for k in ("h", "c")]
    inputs = [TensorSpec(np.dtype(np.uint8), (-1, *policy["obs_shape"]), "obs")]
    outputs = [
        TensorSpec(np.dtype(np.float32), (-1, policy["n_actions"]), "q"),
        TensorSpec(np.dtype(np.int64), (-1,), "action"),
    ]
    return (inputs + state, outputs + state) if lstm else (inputs, outputs)


def input_example(policy: dict[str, Any]) -> dict[str, np.ndarray]:
    """One blank observation (and zero state): what ``predict`` takes, batch size 1."""
    example = {"obs": np.zeros((1, *policy["obs_shape"]), dtype=np.uint8)}
    if policy["memory"] == "lstm":
        example |= {k: np.zeros((1, HIDDEN), dtype=np.float32) for k in ("h", "c")}
    return example


def add_pyfunc_flavor(mlflow_model, path: str | Path, policy: dict[str, Any]) -> None:
    """Add the ``python_function`` flavor (this module as its loader), the signature and an
    input example (written as JSON) to ``mlflow_model`` of the policy folder ``path`` whose
    ``policy.json`` holds ``policy``."""
    import mlflow.pyfunc
    from mlflow.models import ModelSignature
    from mlflow.models.utils import _save_example
    from mlflow.types import Schema

    mlflow.pyfunc.add_to_model(mlflow_model, loader_module=LOADER_MODULE)
    inputs, outputs = _specs(policy)
    mlflow_model.signature = ModelSignature(Schema(inputs), Schema(outputs))
    _save_example(mlflow_model, input_example(policy), str(path))


class PolicyModel:
    """A loaded policy behind MLflow's ``predict``: a batch of observations (and LSTM state)
    in, Q-values and greedy actions (and the next state) out."""

    def __init__(self, policy):
        self.policy = policy

    def predict(self, data: Any, params: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
        if not isinstance(data, dict) or "obs" not in data:
            raise ValueError("the input is a dict of named arrays: obs (and with the LSTM h, c)")
        obs = torch.from_numpy(np.ascontiguousarray(data["obs"], dtype=np.uint8))
        zeros = torch.zeros(1, obs.shape[0], HIDDEN)
        h, c = zeros, zeros.clone()
        if self.policy.recurrent:
            h, c = (
                torch.from_numpy(np.ascontiguousarray(data[k], dtype=np.float32)).unsqueeze(0)
                for k in ("h", "c")
            )
        with torch.inference_mode():
            q, h, c = self.policy.module(obs, h, c)
        out = {"q": q.numpy(), "action": q.argmax(1).numpy().astype(np.int64)}
        if self.policy.recurrent:
            out |= {"h": h.squeeze(0).numpy(), "c": c.squeeze(0).numpy()}
        return out


def _load_pyfunc(path: str, model_config: dict[str, Any] | None = None) -> PolicyModel:
    """MLflow's entry point: the policy in the model folder ``path`` (nothing unpickled; a
    pickled or damaged weights file is a one-line ``ModelLoadError``)."""
    from pongexp.tracking.policy_load import load_policy_folder

    return PolicyModel(load_policy_folder(path))
