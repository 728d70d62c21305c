"""Bad input to the stores, paths and messages: each refusal is one line and a non-zero exit,
given before anything is created or written, and nothing recorded is lost.

The section "Stores, paths and messages" of docs/bad-input.md names the test of each case."""

from __future__ import annotations

from pathlib import Path

from conftest import REPO
from conftest import run_pongexp as run
from test_bad_input import one_line_error

DEMO = str(REPO / "studies" / "demo.toml")


def grid_file(folder: Path, name: str = "real", seeds: str = "0, 1") -> Path:
    study = folder / f"{name}.toml"
    study.write_text(f'[study]\nname = "{name}"\n[grid]\nseed = [{seeds}]\n')
    return study


# --- a damaged queue ----------------------------------------------------------------------------
def test_a_damaged_journal_line_before_others_is_named_with_what_to_do(cli_env, tmp_path):
    from pongexp.campaign.grid import open_queue

    journal = tmp_path / "q.journal"
    queue = open_queue(f"journal:{journal}", "real")
    for cell in ("a", "b"):
        queue.enqueue_trial({}, user_attrs={"cell": cell, "name": cell})
    lines = journal.read_bytes().splitlines(keepends=True)
    for bad in (b"garbage\n", b"[1, 2]\n"):  # not JSON; JSON but not a record
        damaged = b"".join([lines[0], bad, *lines[1:]])
        journal.write_bytes(damaged)
        args = ["grid", str(grid_file(tmp_path)), "--status", "--storage", f"journal:{journal}"]
        line = one_line_error(run(args, cli_env, tmp_path), "line 2 is not a record")
        assert "restore a copy" in line and "not reachable" not in line
        assert journal.read_bytes() == damaged  # left as it was
