"""`pongexp ui` opens the MLflow UI on the study's training runs, rendered in headless Chromium."""

import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request

from backends import free_port
from conftest import ctrl_c_as_from_a_terminal, headless_chromium

from pongexp.tracking.store import EXPERIMENT_KIND, experiment_id, mlflow_client


def _rendered_dom(url: str, profile) -> str:
    cmd = [*headless_chromium(profile), "--window-size=1400,900", "--virtual-time-budget=20000"]
    out = subprocess.run(
        [*cmd, "--dump-dom", url], capture_output=True, text=True, timeout=180, check=False
    )
    return out.stdout


def test_ui_opens_on_the_study_runs_not_on_genai_pages_and_sigterm_frees_its_port(
    tmp_path, empty_store
):
    headless_chromium(tmp_path / "chrome")  # skips where Chromium is missing
    uri = empty_store(tmp_path)
    client = mlflow_client(uri)
    exp = experiment_id(client, "uistudy", uri)
    assert client.get_experiment(exp).tags[EXPERIMENT_KIND[0]] == EXPERIMENT_KIND[1]
    run = client.create_run(exp, run_name="dqn-none-s7", tags={"pongexp.cell": "c"})
    client.log_metric(run.info.run_id, "episode_reward", -20.0, step=0)
    client.set_terminated(run.info.run_id)
    port = free_port()
    proc = _start_ui(
        uri,
        port,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        preexec_fn=ctrl_c_as_from_a_terminal,
    )
    try:
        line = proc.stdout.readline()
        page = re.search(r"http://\S+", line).group(0)
        assert page.startswith(f"http://127.0.0.1:{port}/#/experiments/{exp}/runs")
        _wait_until_it_answers(port, proc)
        for attempt in range(3):  # a busy machine may render before the runs arrive
            dom = _rendered_dom(page, tmp_path / f"chrome{attempt}")
            if "dqn-none-s7" in dom:
                break
        assert "dqn-none-s7" in dom  # the runs table
        assert "first trace" not in dom  # not the GenAI start page ("Send your first trace")
        _stopped_by(proc, port, signal.SIGTERM)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


def test_ui_stopped_by_ctrl_c_leaves_no_server_on_its_port(tmp_path, empty_store):
    # the server (and its workers) once outlived `pongexp ui`, holding the port; SIGTERM is
    # checked after the page above
    uri = empty_store(tmp_path)
    experiment_id(mlflow_client(uri), "uistudy", uri)  # the UI opens on a study that exists
    port = free_port()
    proc = _start_ui(uri, port, stdout=subprocess.DEVNULL, preexec_fn=ctrl_c_as_from_a_terminal)
    try:
        _wait_until_it_answers(port, proc)
        _stopped_by(proc, port, signal.SIGINT)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


def _stopped_by(proc, port: int, sig: int) -> None:
    """Send ``sig`` to `pongexp ui` alone (not its group, as from a terminal); it must end
    128 + ``sig`` and leave no process of the server on ``port``."""
    proc.send_signal(sig)
    assert proc.wait(60) == 128 + sig
    t0 = time.time()
    while _answers(port) or not _free(port):  # every process of the server is gone
        assert time.time() - t0 < 30, f"port {port} still held after `pongexp ui` ended"
        time.sleep(0.2)


def _start_ui(uri: str, port: int, **popen) -> subprocess.Popen:
    """``pongexp ui`` on study ``uistudy`` of ``uri``, in a session of its own: only the
    signals sent to it reach it, and the job runners it starts are its own."""
    cmd = [sys.executable, "-m", "pongexp.cli", "ui", "--study", "uistudy"]
    cmd += ["--port", str(port), "--tracking-uri", uri]
    return subprocess.Popen(cmd, stderr=subprocess.DEVNULL, start_new_session=True, **popen)


def _wait_until_it_answers(port: int, proc, timeout: float = 240) -> None:
    t0 = time.time()
    while not _answers(port):
        assert proc.poll() is None, "mlflow ui exited"
        assert time.time() - t0 < timeout, "mlflow ui did not start"
        time.sleep(0.5)


def _answers(port: int) -> bool:
    try:
        return bool(urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2))
    except OSError:
        return False


def _free(port: int) -> bool:
    """Whether no socket listens on ``port`` (closed connections' TIME_WAIT do not count)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True
