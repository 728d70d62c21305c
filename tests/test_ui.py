"""`pongexp ui` opens the MLflow UI on the study's training runs and on its methods compared,
rendered in headless Chromium, without MLflow's job runner."""

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from backends import free_port
from conftest import ctrl_c_as_from_a_terminal, headless_chromium
from envs import registered_cue_runs

from pongexp.report.models import find_models
from pongexp.report.scores import write_scores
from pongexp.tracking.store import EXPERIMENT_KIND, experiment_id, mlflow_client

pytestmark = pytest.mark.slow  # each test starts the MLflow UI (15-30 s on a quiet machine)

# where the methods test leaves its screenshot besides its own folder (docs/ for the one the
# docs show: PONGEXP_SCREENSHOTS=docs)
SCREENSHOTS = os.environ.get("PONGEXP_SCREENSHOTS")


def _rendered_dom(url: str, profile, budget_ms: int = 20000) -> str:
    """The DOM of ``url`` after ``budget_ms`` of page time; "" where Chromium takes minutes
    (the caller tries again)."""
    cmd = [*headless_chromium(profile), "--window-size=1400,900"]
    cmd += [f"--virtual-time-budget={budget_ms}", "--dump-dom", url]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    except subprocess.TimeoutExpired:
        return ""
    return out.stdout


def test_ui_opens_on_the_runs_and_the_methods_compared_with_no_job_runner_and_sigterm_ends_it(
    tmp_path, empty_store
):
    headless_chromium(tmp_path / "chrome")  # skips where Chromium is missing
    uri = empty_store(tmp_path)
    cells = [("dqn", "lstm", 0), ("dqn", "lstm", 1), ("sarsa", "none", 0), ("sarsa", "none", 1)]
    registered_cue_runs(uri, "uistudy", cells)
    client = mlflow_client(uri)
    exp = experiment_id(client, "uistudy", uri)
    assert client.get_experiment(exp).tags[EXPERIMENT_KIND[0]] == EXPERIMENT_KIND[1]
    models = find_models(client, "uistudy")
    for m, score in zip(models, (4.0, 9.0, -7.0, 1.0), strict=True):
        m.rewards = np.full(3, score)
    write_scores(client, models, games=3, seed=0)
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
        page = re.search(r"http://\S+", proc.stdout.readline()).group(0)
        assert page.startswith(f"http://127.0.0.1:{port}/#/experiments/{exp}/runs")
        methods = re.search(r"http://\S+", proc.stdout.readline()).group(0)
        assert "viewStateShareKey=" in methods and "compareRunsMode=CHART" in methods
        _wait_until_it_answers(port, proc)
        runs = _rendered(page, tmp_path, "dqn-lstm-s0")
        assert "dqn-lstm-s0" in runs  # the runs table
        assert "first trace" not in runs  # not the GenAI start page ("Send your first trace")
        jobs = [
            cmd for cmd in _descendants(proc.pid) if "mlflow.server.jobs" in cmd or "huey" in cmd
        ]
        assert not jobs, jobs  # MLflow's job runner and its huey_consumer processes
        table = _rendered(methods.replace("CHART", "TABLE"), tmp_path, "Group: SARSA")
        assert "Group by: pongexp.method" in table and "Sort: test_reward_mean" in table
        assert "Group: DQN+LSTM" in table and "Group: SARSA" in table
        assert "test_reward_mean" in table and "test_reward_iqm" in table  # the columns
        names = re.findall(r"(?:dqn-lstm|sarsa-none)-s[01]", table)
        assert names[:4] == ["dqn-lstm-s1", "dqn-lstm-s0", "sarsa-none-s1", "sarsa-none-s0"]
        charts = _rendered(methods, tmp_path, "DQN+LSTM (episode_reward_by_step)")
        for key in ("episode_reward_by_step", "episode_length_by_step"):  # a line per method
            assert f"DQN+LSTM ({key})" in charts and f"SARSA ({key})" in charts, key
        # the bars of test_reward_mean: each method's mean over its seeds
        assert re.search(r"test_reward_mean (6\.50 -3\.00|-3\.00 6\.50) ", charts), charts
        png = tmp_path / "ui-methods.png"
        _screenshot(methods, png)
        if SCREENSHOTS:
            shutil.copyfile(png, Path(SCREENSHOTS) / png.name)
        _stopped_by(proc, port, signal.SIGTERM)
    finally:
        _end(proc)


def _end(proc) -> None:
    """End `pongexp ui` where a failed test left it running: SIGTERM first, so that it stops
    its server's process group (SIGKILL alone would leave the server holding its port)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def _descendants(pid: int) -> list[str]:
    """The command lines of every process below ``pid`` (read from /proc)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # ended meanwhile
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], list(children.get(pid, []))
    while todo:
        p = todo.pop()
        todo += children.get(p, [])
        try:
            out.append(
                (Path("/proc") / str(p) / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            )
        except OSError:
            continue
    return out


def _rendered(url: str, tmp_path, wanted: str) -> str:
    """The page's text as headless Chromium renders it, tried again with more time while
    ``wanted`` is not in it yet: on a busy machine the charts page once rendered nothing but
    its style sheets in three tries of 20 s of page time."""
    for attempt, budget_ms in enumerate((20_000, 60_000, 120_000, 240_000)):
        if attempt:
            time.sleep(5)  # the server, busy answering the last try
        dom = _rendered_dom(url, tmp_path / f"chrome-{wanted[:5]}{attempt}", budget_ms)
        body = re.sub(r"<(style|script)\b.*?</\1>", " ", dom, flags=re.S)  # not page text
        text = re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", body)).replace("&amp;", "&")
        if wanted in text:
            break
    return text


def _screenshot(url: str, png: Path) -> None:
    """A screenshot of the page that is not blank."""
    cmd = [*headless_chromium(png.parent / "chrome-shot"), "--window-size=1600,1000"]
    cmd += ["--virtual-time-budget=20000", "--hide-scrollbars", f"--screenshot={png}", url]
    # minutes where the machine is busy: the page's scripts are heavy
    subprocess.run(cmd, capture_output=True, timeout=420, check=False)
    from PIL import Image

    img = np.asarray(Image.open(png).convert("L"), dtype=float)
    assert img.std() > 10 and (img < 128).mean() > 0.002  # not blank: text and lines drawn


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
        _end(proc)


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
