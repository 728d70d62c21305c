"""A published report rebuilt from the archive beside it, in a scratch store, without playing a
test game, and compared with the published one file by file."""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path

from pongexp.report.models import ReportError

ARCHIVE_FOLDER = "archive"  # results/NAME/archive: the runs the report came from, not compared


def reproduce(
    study: str,
    results: Path,
    archive: Path,
    *,
    games: int = 100,
    seed: int = 0,
    progress: Callable[[str], object] = print,
) -> tuple[int, list[str]]:
    """``(files rebuilt, differences)``: ``archive`` imported into a scratch store, the report
    of ``study`` written there on the archive's cached test games (none played; the GIFs only
    where ``results`` has them) and compared with ``results``, its archive folder aside. Each
    difference is one line naming the file; none means byte for byte."""
    from pongexp.archive.import_runs import import_archive
    from pongexp.report.build import build
    from pongexp.report.files import write

    if not results.is_dir():
        raise ReportError(f"published report folder {str(results)!r} is not a folder")
    with tempfile.TemporaryDirectory(prefix="pongexp-reproduce-") as tmp:
        uri = f"sqlite:///{Path(tmp) / 'mlflow.db'}"
        imported, _ = import_archive(archive, uri, progress=lambda s: None)
        progress(f"imported {imported} run(s) from {archive} into a scratch store")
        gifs = any(results.glob("game_*.gif"))
        built = build(
            study,
            games=games,
            tracking_uri=uri,
            seed=seed,
            play=False,
            gifs=gifs,
            progress=progress,
        )
        rebuilt = Path(tmp) / "report"
        write(built, rebuilt)
        return len(_files(rebuilt)), compare(rebuilt, results)


def _files(folder: Path) -> set[str]:
    """Every file under ``folder`` as a relative path, the archive folder aside."""
    return {
        str(p.relative_to(folder))
        for p in folder.rglob("*")
        if p.is_file() and p.relative_to(folder).parts[0] != ARCHIVE_FOLDER
    }


def compare(rebuilt: Path, published: Path) -> list[str]:
    """One line per file that differs between the two folders, or is in one alone."""
    new, old = _files(rebuilt), _files(published)
    out = [f"{name}: published, not rebuilt" for name in sorted(old - new)]
    out += [f"{name}: rebuilt, not published" for name in sorted(new - old)]
    out += [
        f"{name}: differs"
        for name in sorted(new & old)
        if (rebuilt / name).read_bytes() != (published / name).read_bytes()
    ]
    return out
