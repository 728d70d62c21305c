"""A policy's files, the data of the MLflow flavor ``pongexp`` (this module is the flavor):
written, and checked before anything of them is loaded. Two files of data, never code:

- ``weights.pt``: the Q-network's ``state_dict`` (tensors only), written with ``torch.save``
  and read with ``torch.load(weights_only=True)``, which refuses any pickled object that is
  not a tensor or a plain container;
- ``policy.json``: the format, the network's shape (memory, obs_shape, n_actions), the
  SHA-256 of ``weights.pt`` and the run's metadata (env settings, study, seed ...).

Its ``MLmodel`` also carries the ``python_function`` flavor, whose loader is
``pongexp.tracking.pyfunc`` (code from pongexp, data from the model folder), so that
``mlflow.pyfunc.load_model`` and ``mlflow models serve`` take it; a model whose ``MLmodel``
names another loader, code or a pickled ``python_model`` is refused.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any

import torch

from pongexp.agent.nets import QNetwork
from pongexp.agent.play import env_config
from pongexp.config import ConfigError, is_int
from pongexp.tracking.pyfunc import add_pyfunc_flavor, check_pyfunc_conf
from pongexp.tracking.store import first_line
from pongexp.tracking.untrusted import read_format_json, read_yaml

FORMAT = "pongexp-policy"
FORMAT_VERSION = 1
POLICY_FILE = "policy.json"
WEIGHTS_FILE = "weights.pt"
MLMODEL_FILE = "MLmodel"
FLAVOR_NAME = "pongexp"
MAX_POLICY_BYTES = 1 << 20  # policy.json is a few hundred bytes
MAX_WEIGHTS_BYTES = 1 << 30  # the paper's net is ~2 MB


class ModelLoadError(RuntimeError):
    """A model could not be found or loaded; the message is one line."""


# --- writing -----------------------------------------------------------------------------------
def _cpu_state(net: QNetwork) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu", copy=True).contiguous() for k, v in net.state_dict().items()}


def save_policy(net: QNetwork, meta: dict[str, Any], path: str | Path) -> Path:
    """Write ``net`` and ``meta`` as a policy directory (``weights.pt`` + ``policy.json``)."""
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    weights = out / WEIGHTS_FILE
    torch.save(_cpu_state(net), weights)
    policy = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "memory": net.memory,
        "obs_shape": [int(x) for x in net.obs_shape],
        "n_actions": int(net.n_actions),
        "weights": WEIGHTS_FILE,
        "weights_sha256": hashlib.sha256(weights.read_bytes()).hexdigest(),
        "meta": json.loads(json.dumps(meta, default=str)),
    }
    (out / POLICY_FILE).write_text(json.dumps(policy, indent=1, sort_keys=True))
    return out


def save_model(path: str, mlflow_model, net: QNetwork, meta: dict[str, Any], **_: Any) -> None:
    """The flavor's ``save_model`` (called by ``mlflow.models.Model.log``): the policy files
    plus an ``MLmodel`` that names them."""
    save_policy(net, meta, path)
    write_mlmodel(path, mlflow_model)


def write_mlmodel(path: str | Path, mlflow_model) -> None:
    """Write the ``MLmodel`` of the policy folder ``path`` (``policy.json`` and ``weights.pt``,
    checked): the ``pongexp`` flavor, and the ``python_function`` flavor whose loader is
    ``pongexp.tracking.pyfunc`` (code from pongexp, data from the folder), with the signature
    and an input example."""
    from mlflow.models.model import MLMODEL_FILE_NAME

    label = str(path)
    policy = check_policy(label, Path(path) / POLICY_FILE)
    mlflow_model.add_flavor(
        FLAVOR_NAME,
        format=FORMAT,
        format_version=FORMAT_VERSION,
        policy=POLICY_FILE,
        weights=WEIGHTS_FILE,
        torch_version=torch.__version__.split("+")[0],
    )
    add_pyfunc_flavor(mlflow_model, path, policy)
    mlflow_model.save(str(Path(path) / MLMODEL_FILE_NAME))


# --- checking ----------------------------------------------------------------------------------
def check_policy(model_uri: str, path: Path) -> dict[str, Any]:
    bad = f"cannot load model {model_uri!r}"
    if not path.is_file():
        raise ModelLoadError(
            f"{bad}: it has no {POLICY_FILE}, so it is not a pongexp policy (models of the "
            "earlier TorchScript format are refused: loading them would unpickle code)"
        )
    kind = (FORMAT, FORMAT_VERSION, "a pongexp policy")
    policy = read_format_json(path, f"{bad}: {POLICY_FILE}", MAX_POLICY_BYTES, ModelLoadError, kind)
    shape = policy.get("obs_shape")
    if not (
        isinstance(shape, list)
        and len(shape) == 3
        and all(is_int(x) for x in shape)
        and 1 <= shape[0] <= 16
        and all(36 <= x <= 1024 for x in shape[1:])
    ):
        raise ModelLoadError(f"{bad}: obs_shape {shape!r} is not [stack, height, width]")
    n = policy.get("n_actions")
    if not (is_int(n) and 1 <= n <= 18):
        raise ModelLoadError(f"{bad}: n_actions {n!r} is not 1..18")
    if policy.get("memory") not in ("none", "lstm"):
        raise ModelLoadError(f"{bad}: memory {policy.get('memory')!r} is not none or lstm")
    if policy.get("weights") != WEIGHTS_FILE:
        raise ModelLoadError(f"{bad}: weights file {policy.get('weights')!r} is not weights.pt")
    digest = policy.get("weights_sha256")
    if not (isinstance(digest, str) and re.fullmatch(r"[0-9a-f]{64}", digest)):
        raise ModelLoadError(f"{bad}: {POLICY_FILE} has no valid weights_sha256")
    if not isinstance(policy.get("meta", {}), dict):
        raise ModelLoadError(f"{bad}: {POLICY_FILE} meta is not a table")
    try:  # the env it is played on, with the bounds of a run's config
        env_config(policy.get("meta", {}))
    except ConfigError as e:
        raise ModelLoadError(f"{bad}: {POLICY_FILE} meta {e}") from None
    return policy


def check_mlmodel(model_uri: str, path: Path | None) -> None:
    """Refuse a model whose ``MLmodel`` would have MLflow run code: a ``python_function``
    flavor with another loader module, code paths or a pickled ``python_model``. Read as data
    (safe YAML) before anything else of the model is loaded."""
    if path is None:
        return
    bad = f"cannot load model {model_uri!r}"
    spec = read_yaml(path, f"{bad}: {MLMODEL_FILE}", MAX_POLICY_BYTES, ModelLoadError)
    if not isinstance(spec, dict):
        raise ModelLoadError(f"{bad}: {MLMODEL_FILE} is not a table")
    check_pyfunc_conf(spec.get("flavors"), bad, ModelLoadError)


def load_weights(model_uri: str, path: Path, policy: dict[str, Any]) -> QNetwork:
    bad = f"cannot load model {model_uri!r}"
    if not path.is_file():
        raise ModelLoadError(f"{bad}: {WEIGHTS_FILE} is missing")
    if path.stat().st_size > MAX_WEIGHTS_BYTES:
        raise ModelLoadError(f"{bad}: {WEIGHTS_FILE} is too large")
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != policy["weights_sha256"]:
        raise ModelLoadError(f"{bad}: {WEIGHTS_FILE} does not match its checksum")
    try:  # tensors and plain containers only: a pickled object is refused, never built
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # noqa: BLE001
        raise ModelLoadError(
            f"{bad}: {WEIGHTS_FILE} is not a state_dict of tensors ({type(e).__name__})"
        ) from None
    shape = (tuple(policy["obs_shape"]), policy["n_actions"], policy["memory"])
    return net_from_state(bad, WEIGHTS_FILE, state, *shape)


def net_from_state(
    bad: str, what: str, state: Any, obs_shape: tuple, n_actions: int, memory: str
) -> QNetwork:
    """A ``QNetwork`` of that shape holding ``state`` (a state_dict of tensors only, that fits
    it exactly), in eval mode; else a one-line ModelLoadError starting ``bad``."""
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise ModelLoadError(f"{bad}: {what} is not a state_dict of tensors")
    net = QNetwork(obs_shape, n_actions, memory)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ModelLoadError(f"{bad}: weights do not fit the network: {first_line(e)}") from None
    return net.eval()
