"""A registered policy through MLflow's own interface: ``mlflow.pyfunc.load_model`` and
``mlflow models serve`` give the Q-values and greedy actions that ``load_policy`` gives, from a
model of data only (no pickled ``python_model``)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from pongexp.agent.nets import QNetwork
from pongexp.config import make_config
from pongexp.tracking.policy_load import load_policy
from pongexp.tracking.registry import log_policy, policy_meta
from pongexp.tracking.run import RunTracker

BATCH = 5


@pytest.fixture(scope="module")
def registered(tmp_path_factory, empty_store) -> tuple[str, dict[str, str]]:
    """A store holding one registered version of each memory, logged by ``log_policy`` from
    a net with random weights (what a finished run registers): (uri, memory -> model URI)."""
    uri = empty_store(tmp_path_factory.mktemp("pyfunc"))
    models = {}
    for i, memory in enumerate(("none", "lstm")):
        cfg = make_config({"study": "pyf", "memory": memory, "episodes": 1})
        tracker = RunTracker(cfg, uri)
        tracker.open()
        torch.manual_seed(i)
        net = QNetwork((4, 80, 64), 6, memory)
        version = log_policy(tracker, net, policy_meta(cfg, (80, 64), 6))
        models[memory] = f"models:/{cfg.registered_model_name}/{version}"
    return uri, models


def batch(memory: str, seed: int = 0) -> dict[str, np.ndarray]:
    """``BATCH`` random stacked observations (and, with the LSTM, a random state)."""
    rng = np.random.default_rng(seed)
    x = {"obs": rng.integers(0, 256, (BATCH, 4, 80, 64), dtype=np.uint8)}
    if memory == "lstm":
        x |= {k: rng.standard_normal((BATCH, 256)).astype(np.float32) for k in ("h", "c")}
    return x


def expected(model_uri: str, uri: str, x: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """What ``load_policy``'s module answers for ``x``."""
    policy = load_policy(model_uri, uri)
    zeros = torch.zeros(1, BATCH, 256)
    h, c = (torch.from_numpy(x[k])[None] if k in x else zeros for k in ("h", "c"))
    with torch.no_grad():
        q, h, c = policy.module(torch.from_numpy(x["obs"]), h, c)
    return {"q": q.numpy(), "action": q.argmax(1).numpy(), "h": h[0].numpy(), "c": c[0].numpy()}


@pytest.mark.parametrize("memory", ["none", "lstm"])
def test_pyfunc_load_model_predicts_what_load_policy_plays(registered, memory, monkeypatch):
    import mlflow.artifacts
    import mlflow.pyfunc

    uri, models = registered
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    model = mlflow.pyfunc.load_model(models[memory])
    x = batch(memory)
    got, want = model.predict(x), expected(models[memory], uri, x)
    np.testing.assert_array_equal(got["action"], want["action"])
    np.testing.assert_allclose(got["q"], want["q"], rtol=0, atol=1e-6)
    assert got["action"].dtype == np.int64 and got["q"].shape == (BATCH, 6)
    names = ["obs", "h", "c"] if memory == "lstm" else ["obs"]
    assert model.metadata.get_input_schema().input_names() == names
    assert set(got) == set(model.metadata.get_output_schema().input_names())
    if memory == "lstm":
        for k in ("h", "c"):
            np.testing.assert_allclose(got[k], want[k], rtol=0, atol=1e-6)
    # the input example MLflow shows is one blank observation, and predicts
    example = model.input_example
    assert set(example) == set(names) and example["obs"].shape == (1, 4, 80, 64)
    assert model.predict(example)["action"].shape == (1,)
    # data files only: no pickle, no code
    root = MlflowClient(uri, uri).get_model_version_download_uri(*models[memory].split("/")[1:])
    files = {Path(a.path).name for a in mlflow.artifacts.list_artifacts(artifact_uri=root)}
    assert files == {
        "MLmodel",
        "policy.json",
        "weights.pt",
        "input_example.json",
        "serving_input_example.json",
    }
    conf = model.metadata.flavors["python_function"]
    assert conf["loader_module"] == "pongexp.tracking.pyfunc" and "python_model" not in conf


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def post(url: str, body: dict) -> dict:
    req = urllib.request.Request(
        url, json.dumps(body).encode(), {"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(req, timeout=60) as answer:
        return json.loads(answer.read())


@pytest.mark.slow  # the server starts in 10-20 s
def test_mlflow_models_serve_answers_with_the_greedy_actions(registered, tmp_path):
    uri, models = registered
    port = free_port()
    bin_dir = Path(sys.executable).parent
    env = {
        **os.environ,
        "MLFLOW_TRACKING_URI": uri,
        "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}",  # it runs uvicorn
    }
    mlflow_cli = bin_dir / "mlflow"  # the console script beside this interpreter
    cmd = [str(mlflow_cli)] if mlflow_cli.exists() else [sys.executable, "-m", "mlflow"]
    cmd += ["models", "serve", "-m", models["lstm"]]
    cmd += ["--env-manager", "local", "-h", "127.0.0.1", "-p", str(port)]
    log = tmp_path / "serve.log"
    with log.open("w") as out:
        server = subprocess.Popen(
            cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        deadline = time.monotonic() + 120
        while True:
            assert server.poll() is None, log.read_text()[-3000:]
            assert time.monotonic() < deadline, "no answer in 120 s: " + log.read_text()[-3000:]
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=5):
                    break
            except (urllib.error.URLError, ConnectionError):
                time.sleep(0.5)
        x = batch("lstm", seed=1)
        body = {"inputs": {k: v.tolist() for k, v in x.items()}}
        got = post(f"http://127.0.0.1:{port}/invocations", body)["predictions"]
        want = expected(models["lstm"], uri, x)
        assert got["action"] == want["action"].tolist()
        np.testing.assert_allclose(np.array(got["q"]), want["q"], rtol=0, atol=1e-5)
        np.testing.assert_allclose(np.array(got["h"]), want["h"], rtol=0, atol=1e-5)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(timeout=20)
