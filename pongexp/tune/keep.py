"""A tuning study kept in an archive folder as its trials finish, and resumed from it.

``tune --archive DIR`` (``make tune``) exports, after each trial that ends, the study's
finished MLflow runs (``pongexp export``: the trials' seed runs, complete and pruned, and their
parent) and its Optuna trials into ``DIR/optuna.journal`` (a journal file of the method
studies, written whole). A trial that was running then is kept as an uncounted FAIL and its
values queued again, so the next machine trains it anew (its checkpoint stayed behind). On a
new machine the same command imports both first: the runs into the MLflow store (runs already
there skipped) and the Optuna studies into a storage that lacks them, with the same trial
numbers, so no finished trial is trained again.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from pongexp.campaign import workqueue
from pongexp.campaign.storage import open_storage

JOURNAL = "optuna.journal"
KEPT_STATES = ("COMPLETE", "PRUNED", "FAIL")


@contextlib.contextmanager
def _locked(folder: Path):
    """One writer of ``folder`` at a time (workers of one machine may finish trials at once)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _copy_trials(source, target_storage, name: str) -> int:
    """Copy ``source`` (a method's Optuna study) into ``target_storage`` as study ``name``:
    its user attributes, every trial that ended (same numbers), a running or waiting one as
    an uncounted FAIL with its values queued again. Returns the trials copied."""
    import optuna

    target = optuna.create_study(study_name=name, storage=target_storage, direction="maximize")
    for key, value in source.user_attrs.items():
        target.set_user_attr(key, value)
    again = []
    for t in source.get_trials(deepcopy=False):
        if t.state.name in KEPT_STATES:
            target.add_trial(t)
            continue
        placeholder = optuna.trial.create_trial(
            state=optuna.trial.TrialState.FAIL,
            params=t.params,
            distributions=t.distributions,
            user_attrs={"left_running": True},
        )
        target.add_trial(placeholder)
        params = t.params or t.user_attrs.get(workqueue.QUEUED_PARAMS)
        if params:
            again.append((t.number, params))
    for number, params in again:
        attrs = {"requeued_from": number, workqueue.QUEUED_PARAMS: params}
        target.enqueue_trial(params, user_attrs=attrs)
    return len(source.get_trials(deepcopy=False))


def save_trials(method_studies: dict[str, object], folder: Path) -> Path:
    """Write the method studies (name -> Optuna study) into ``folder/optuna.journal``, whole."""
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".optuna-", suffix=".part")
    os.close(fd)
    os.unlink(tmp)  # the journal backend creates it
    try:
        storage = open_storage(f"journal:{tmp}")
        for name, method_study in method_studies.items():
            _copy_trials(method_study, storage, name)
        del storage
        os.replace(tmp, folder / JOURNAL)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    return folder / JOURNAL


def keep(
    study: str,
    method_studies: dict[str, object],
    folder: str | Path,
    tracking_uri: str,
    progress: Callable[[str], None] = lambda s: None,
) -> int:
    """Export the study's finished runs and its Optuna trials into ``folder``; returns the
    runs exported."""
    from pongexp.archive.export import export_study

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with _locked(folder):
        count = export_study(study, folder, tracking_uri, progress=progress)
        save_trials(method_studies, folder)
    return count


def resume_from(
    folder: str | Path, storage, names: list[str], tracking_uri: str
) -> tuple[list[str], int]:
    """Import ``folder`` (an archive ``keep`` wrote): its runs into the MLflow store and each
    Optuna study of ``names`` that the storage lacks. Returns (the studies imported, the runs
    imported). A folder without an archive imports nothing."""
    import optuna

    from pongexp.archive.import_runs import import_archive
    from pongexp.archive.read import ArchiveError

    folder = Path(folder)
    runs = 0
    if (folder / "manifest.json").is_file():
        runs, _ = import_archive(folder, tracking_uri, progress=lambda s: None)
    journal = folder / JOURNAL
    if not journal.is_file() or journal.is_symlink():
        return [], runs
    have = {s.study_name for s in optuna.get_all_study_summaries(storage, include_best_trial=False)}
    wanted = [n for n in names if n not in have]
    imported = []
    with tempfile.TemporaryDirectory() as tmp:  # the archive's folder is read, never written
        copy = Path(tmp) / JOURNAL
        shutil.copyfile(journal, copy)
        try:  # untrusted: JSON records only, checked by Optuna as it replays them
            source = open_storage(f"journal:{copy}", read_only=True)
            summaries = optuna.get_all_study_summaries(source, include_best_trial=False)
            archived = {
                s.study_name: optuna.load_study(study_name=s.study_name, storage=source)
                for s in summaries
                if s.study_name in wanted
            }
        except Exception as e:  # noqa: BLE001 - any damage is one line naming the file
            why = (str(e).splitlines() or [""])[0].replace(str(copy), str(journal))
            raise ArchiveError(
                f"archive {str(journal)!r} is not an Optuna journal ({type(e).__name__}: {why})"
            ) from None
        for name, method_study in archived.items():  # while its copy is there to read
            _copy_trials(method_study, storage, name)
            imported.append(name)
    return imported, runs
