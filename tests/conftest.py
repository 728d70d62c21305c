"""Shared fixtures: a temporary MLflow store per test, small configs."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]


def bf16_in_hardware(monkeypatch, present: bool) -> None:
    """Make this CPU look as if it had (or lacked) bf16 arithmetic, for ``precision = "auto"``."""
    from pongexp.runtime import CPU_BF16_CHECKS

    for name in CPU_BF16_CHECKS:
        monkeypatch.setattr(torch.cpu, name, lambda: present, raising=False)


@pytest.fixture
def store(tmp_path, monkeypatch):
    """A fresh SQLite MLflow store in a temporary directory; the test runs inside it."""
    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    from pongexp.tracking import init_store

    init_store(uri)
    return uri


def headless_chromium(profile: Path) -> list[str]:
    """Debian's Chromium, headless, with a new profile and no background networking (this
    machine refuses it); skips the test where Chromium is not installed (.ci/run installs it)."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run"]
    flags += ["--disable-background-networking", "--disable-component-update", "--disable-sync"]
    return [chromium, *flags, f"--user-data-dir={profile}"]


def pongexp_cmd() -> list[str]:
    """The installed console script next to this interpreter."""
    exe = Path(sys.executable).with_name("pongexp")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "pongexp.cli"]


@pytest.fixture
def cli_env(store):
    env = dict(os.environ)
    env["MLFLOW_TRACKING_URI"] = store
    env.setdefault("OMP_NUM_THREADS", "1")  # tests run side by side with their subprocesses
    return env
