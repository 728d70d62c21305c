"""Shared fixtures: a temporary MLflow store per test, small configs."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import pytest

# two test processes share the cores with the commands they start: a command's OpenMP threads
# that spin while they wait (the default) take the cores from the rest: a grid of one worker
# on 2 torch threads took 5x as long beside two other training processes (docs/testing.md);
# set before torch loads OpenMP
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]


def _postgres_tests_left_out() -> str:
    """Why the tests marked ``postgres`` are not run here ("" when they are): no server at
    $PONGEXP_TEST_PG outside CI. Under CI (``CI=true``) they run, and a missing server fails
    them: a silent skip there would hide the scale-out tests."""
    from backends import PG, postgres_unreachable

    if os.environ.get("CI") == "true":
        return ""
    why = postgres_unreachable()
    return why and f"needs PostgreSQL at {PG} ($PONGEXP_TEST_PG): {why}"


def pytest_collection_modifyitems(config, items):
    if not _postgres_tests_left_out():
        return
    left_out = [item for item in items if "postgres" in item.keywords]
    if left_out:
        config.hook.pytest_deselected(items=left_out)
        items[:] = [item for item in items if "postgres" not in item.keywords]


def pytest_terminal_summary(terminalreporter):
    why = _postgres_tests_left_out()
    if why:  # one line for all of them
        terminalreporter.write_line(
            f"SKIPPED the PostgreSQL tests (-m postgres): {why}; "
            "`bash .ci/postgres` (as root) installs and starts one"
        )


@pytest.fixture(autouse=True)
def _real_pong_only_in_slow_tests(request, monkeypatch):
    """An ALE emulator (real Pong) started by a test not marked ``slow`` fails it: such a
    test belongs out of `make test-fast`. The commands a test starts as processes of their own
    are not watched."""
    if "slow" in request.keywords:
        return
    from ale_py import vector_env

    def refused(*args, **kwargs):
        pytest.fail("this test plays real Pong (ale-py): mark it pytest.mark.slow", pytrace=False)

    monkeypatch.setattr(vector_env, "AtariVectorEnv", refused)


def bf16_in_hardware(monkeypatch, present: bool) -> None:
    """Make this CPU look as if it had (or lacked) bf16 arithmetic, for ``precision = "auto"``."""
    from pongexp.runtime import CPU_BF16_CHECKS

    for name in CPU_BF16_CHECKS:
        monkeypatch.setattr(torch.cpu, name, lambda: present, raising=False)


@pytest.fixture(scope="session", autouse=True)
def _temporary_files_in_the_suite(tmp_path_factory):
    """The temporary files of the code under test (cell locks, MLflow's database init locks)
    and its cache, in this process and the commands it starts, go to the suite's own folder,
    not the host's; torch inductor's compile cache stays where it was, shared across runs."""
    # codecache fixes its precompiled headers' folder when imported, the rest of the cache is
    # looked up at each compile
    import torch._inductor.codecache  # noqa: F401
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())
    folder = str(tmp_path_factory.mktemp("tmp"))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TMPDIR", folder)
        # new SQLite stores' template (store_template): made once per test process
        mp.setenv("PONGEXP_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        mp.setattr(tempfile, "tempdir", folder)
        yield


@pytest.fixture(scope="session")
def empty_store() -> Callable[[Path], str]:
    """``empty_store(folder)``: a new, empty MLflow SQLite store ``folder/mlflow.db``, its URI
    (a copy of the suite's migrated template after the first: ``store_template``)."""
    from pongexp.tracking.store_setup import init_store

    def make(folder: Path) -> str:
        folder.mkdir(parents=True, exist_ok=True)
        return init_store(f"sqlite:///{folder / 'mlflow.db'}")

    return make


@pytest.fixture
def store(tmp_path, monkeypatch, empty_store):
    """A new SQLite MLflow store in a temporary directory; the test runs inside it."""
    monkeypatch.chdir(tmp_path)
    uri = empty_store(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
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


class SmallDisk:
    """A 16 MiB file system of a test's own at ``path``: to fill up or make read-only."""

    def __init__(self, path: Path):
        self.path = path

    def remount(self, ro: bool) -> None:
        flag = "ro" if ro else "rw"
        subprocess.run(["mount", "-o", f"remount,{flag}", str(self.path)], check=True)

    def fill(self, leave: int = 0) -> None:
        """Fill the disk until it is full, then free ``leave`` bytes."""
        filler = self.path / "filler"
        with open(filler, "wb") as f:
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:
                pass
        os.truncate(filler, max(0, filler.stat().st_size - leave))


@pytest.fixture
def small_disk(tmp_path):
    """A ``SmallDisk``, or skip where no file system can be mounted (it needs root)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mnt)]
    if subprocess.run(mount, capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    yield SmallDisk(mnt)
    # lazily: the test process's database connection pool may still hold a file open there
    subprocess.run(["umount", "--lazy", str(mnt)], check=False)


def ctrl_c_as_from_a_terminal() -> None:
    """``preexec_fn`` of a command a test sends SIGINT to: a suite started in the background
    (CI) inherits SIGINT ignored, and so would the command; a terminal's Ctrl-C is not."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def signal_state(pid: int) -> str:
    """Process ``pid``'s blocked, ignored and caught signal masks, for a failure message."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return "gone"
    return " ".join(line for line in lines if line.startswith(("SigBlk", "SigIgn", "SigCgt")))


def pongexp_cmd() -> list[str]:
    """The installed console script next to this interpreter."""
    exe = Path(sys.executable).with_name("pongexp")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "pongexp.cli"]


def run_pongexp(args, env, cwd, timeout=300) -> subprocess.CompletedProcess:
    """``pongexp ARGS`` in ``cwd`` with ``env``; its exit status and output."""
    return subprocess.run(
        [*pongexp_cmd(), *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture
def cli_env(store):
    env = dict(os.environ)
    env["MLFLOW_TRACKING_URI"] = store
    env.setdefault("OMP_NUM_THREADS", "1")  # tests run side by side with their subprocesses
    return env
