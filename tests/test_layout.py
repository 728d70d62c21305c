"""The package layout: modules small enough to read, the layering as pyproject.toml states it;
the suite's tiers: no real Pong in a test not marked slow."""

import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "pongexp"
MAX_LINES = 400


def test_no_module_is_over_400_lines():
    sizes = {p.relative_to(PACKAGE): len(p.read_text().splitlines()) for p in PACKAGE.rglob("*.py")}
    assert len(sizes) > 40  # the whole package was seen
    assert {str(p): n for p, n in sizes.items() if n > MAX_LINES} == {}


def test_the_import_contract_holds_and_catches_an_upward_import(tmp_path):
    lint = Path(sys.executable).parent / "lint-imports"
    root = PACKAGE.parent
    ok = subprocess.run([str(lint)], cwd=root, capture_output=True, text=True)
    assert ok.returncode == 0 and "2 kept, 0 broken" in ok.stdout, ok.stdout + ok.stderr
    # the same contracts over a copy of the package where the agent imports the tracking layer
    # and the config's fields import its checks from inside a function
    subprocess.run(["cp", "-r", str(PACKAGE), str(tmp_path / "pongexp")], check=True)
    (tmp_path / "pyproject.toml").write_text((root / "pyproject.toml").read_text())
    nets = tmp_path / "pongexp" / "agent" / "nets.py"
    nets.write_text(nets.read_text() + "\nfrom pongexp.tracking import store  # noqa\n")
    run = tmp_path / "pongexp" / "config" / "run.py"
    late = "\ndef _late():\n    from pongexp.config.values import make_config  # noqa\n"
    run.write_text(run.read_text() + late)
    env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
    bad = subprocess.run([str(lint)], cwd=tmp_path, capture_output=True, text=True, env=env)
    assert bad.returncode != 0
    assert "pongexp.agent is not allowed to import pongexp.tracking" in bad.stdout, bad.stdout
    assert "pongexp.config.run is not allowed to import pongexp.config.values" in bad.stdout


def test_a_test_not_marked_slow_cannot_play_real_pong():
    # conftest refuses the emulator outside the tests marked slow: `make test-fast` stays fast
    from pongexp.agent.env import PongVecEnv
    from pongexp.config import make_config

    with pytest.raises(pytest.fail.Exception, match="mark it pytest.mark.slow"):
        PongVecEnv(make_config({}), 1)
