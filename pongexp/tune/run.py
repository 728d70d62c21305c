"""``pongexp tune``: Optuna studies over a study's run values (lr, ε schedule, ...) with pruning.

A study file's ``[tune]`` table (``tune.config``) holds the search space, the objective, the
sampler and the pruner. Each method (algorithm × memory) gets its own Optuna study
``{study}:tune:{algorithm}-{memory}`` (``tune.study``) on the same storages as the grid, and
its own MLflow parent run ``tune-{algorithm}-{memory}`` (``tune.parent``) whose nested runs are
the trials (``tune.trial``). Workers (``tune.worker``) are ``pongexp worker --study NAME
--tune`` processes, here or on other machines; ``--export`` writes the best parameters as a
study file (``tune.export``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pongexp.campaign import workqueue
from pongexp.campaign.workers import (
    Stores,
    deadline_after,
    minutes_left,
    open_stores,
    spawn,
    usable_cores,
    watch,
)
from pongexp.config import ConfigError, StudyConfig
from pongexp.runtime import interrupted_status
from pongexp.tune.config import TuneSpec, parse_tune_table
from pongexp.tune.export import export_best
from pongexp.tune.keep import resume_from
from pongexp.tune.parent import log_parent
from pongexp.tune.study import (
    best_trial,
    count_trials,
    format_params,
    optuna_study_name,
    publish,
    published_study,
    running_line,
)
from pongexp.tune.worker import keep_archive, prepare_method, run_tune_worker


def _check_export(study: StudyConfig, export: str | None) -> None:
    if not export:
        return
    out = Path(export).expanduser().resolve()
    if not out.parent.is_dir():
        raise ConfigError(f"--export: folder {str(Path(export).parent)!r} does not exist")
    if study.path and out == Path(study.path).resolve():
        raise ConfigError(f"--export: {export!r} is the study file itself")


def tune(
    study: StudyConfig,
    trials: int | None = None,
    workers: int = 1,
    storage: str | None = None,
    tracking_uri: str | None = None,
    export: str | None = None,
    stop_after: float | None = None,
    archive: str | None = None,
) -> int:
    """Tune every method of ``study`` until each has ``trials`` finished trials (default: the
    [tune] table's ``trials``), print a summary, and write the best parameters to ``export``.
    No trial starts after ``stop_after`` minutes; those running then finish. ``archive``:
    import the runs and trials it holds first, and export them into it as each trial ends
    (``tune.keep``), so another machine goes on from there.

    Crash-safe: run it again to finish what is left. Returns the exit status: 0 when every
    method reached its trial count (and the export, if asked, was written)."""
    spec = parse_tune_table(study)
    if trials is not None and trials < 1:
        raise ConfigError(f"--trials: must be >= 1, got {trials}")
    if workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {workers}")
    _check_export(study, export)
    deadline = deadline_after(stop_after)
    target = trials or spec.trials
    stores = open_stores(storage, tracking_uri, study.name)
    if archive:
        names = [optuna_study_name(study.name, *m) for m in spec.methods]
        _import_archive(archive, stores, names)
    prepared, todo = _prepare_methods(stores, study, spec, target=target)
    workers = _workers_that_fit(workers, todo, spec)
    try:
        status = _run_workers(
            study,
            stores,
            prepared,
            target=target,
            workers=workers,
            deadline=deadline,
            archive=archive,
        )
    except KeyboardInterrupt as e:
        print("tuning interrupted: run the same command again to continue", flush=True)
        return interrupted_status(e)
    return max(status, _finish(study, spec, prepared, target, export))


def _import_archive(archive: str, stores: Stores, names: list[str]) -> None:
    """Import the runs of ``archive`` and the trials of the Optuna studies ``names`` it holds."""
    imported, runs = resume_from(archive, stores.storage, names, stores.tracking_uri)
    if imported or runs:
        print(
            f"{archive}: imported {runs} run(s), the trials of {', '.join(imported) or 'no study'}"
        )


def _prepare_methods(
    stores: Stores, study: StudyConfig, spec: TuneSpec, *, target: int
) -> tuple[dict, int]:
    """Each method's Optuna study (published, its dead workers' trials re-queued) and parent
    run, by method, and how many trials are left to run in all; prints each method's count."""
    prepared: dict[tuple[str, str], tuple[Any, str]] = {}
    todo_all = 0
    for method in spec.methods:
        method_study, parent_id = prepare_method(stores, study, spec, method, target)
        publish(method_study, study, target)  # what a worker on any machine needs
        prepared[method] = method_study, parent_id
        label = "-".join(method)
        recovered = workqueue.recover_dead_local(method_study)
        if recovered:
            print(
                f"{label}: re-queued {len(recovered)} trial(s) of dead workers: "
                f"{', '.join(recovered)}"
            )
        counts = count_trials(method_study)
        todo = max(0, target - counts.finished)
        todo_all += todo
        print(f"{label}: {counts.finished} of {target} trials finished; {todo} to run", flush=True)
    return prepared, todo_all


def _workers_that_fit(asked: int, todo: int, spec: TuneSpec) -> int:
    """No more workers than trials to run, nor than the cores hold trials of
    ``seeds_per_trial`` runs at once: a worker beyond that would still take its share of the
    cores' threads. Prints a note when fewer than asked."""
    fit = max(1, usable_cores() // spec.seeds_per_trial)
    workers = max(1, min(asked, todo, fit))
    if workers < min(asked, todo):
        print(
            f"note: {workers} worker(s) of the {asked} asked for: each trial trains its "
            f"{spec.seeds_per_trial} seeds at once on the {usable_cores()} core(s)"
        )
    return workers


def _run_workers(
    study: StudyConfig,
    stores: Stores,
    prepared: dict,
    *,
    target: int,
    workers: int,
    deadline: float | None,
    archive: str | None,
) -> int:
    """Run the trials in this process (one worker), else in ``workers`` worker processes
    while their progress is shown; returns their exit status (0 in this process)."""
    if workers == 1:
        run_tune_worker(study, stores, target, deadline=deadline, archive=archive)
        return 0
    args = ["--study", study.name, "--tune", "--storage", stores.storage_url]
    args += ["--tracking-uri", stores.tracking_uri, *minutes_left(deadline)]
    args += ["--archive", archive] if archive else []
    procs = spawn(workers, args, lambda i: ["--worker-index", str(i)])
    status = watch(procs, lambda: _progress(prepared, target))
    # Each worker logs its method's parent after each trial, from counts that another
    # worker's last trial can make stale; with every local worker gone they are final.
    for method_study, parent_id in prepared.values():
        log_parent(stores.client, parent_id, method_study, target)
    if archive:
        keep_archive(study, stores, prepared, archive)
    return status


def serve_tuning(
    study: str,
    storage: str | None,
    tracking_uri: str | None,
    threads: int = 0,
    worker_index: int = 0,
    deadline: float | None = None,
    archive: str | None = None,
) -> int:
    """``pongexp worker --tune``: run trials of the study that ``pongexp tune`` queued under
    the name ``study`` until each method has its trials (none starts after ``deadline``);
    returns how many this worker ran. ``worker_index`` seeds this worker's sampler apart from
    the others'; ``archive``: as ``tune``'s, written after each trial this worker ends."""
    config, target = published_study(storage, study)
    stores = open_stores(storage, tracking_uri, config.name)
    return run_tune_worker(config, stores, target, threads, worker_index, deadline, archive)


def _progress(prepared: dict, target: int) -> str:
    lines = []
    for method, (method_study, _) in prepared.items():
        counts = count_trials(method_study)
        lines.append(
            f"{'-'.join(method)}: {counts.finished}/{target} finished ({counts.pruned} pruned), "
            f"{counts.running} running, {counts.failed} failed"
        )
        trials = method_study.get_trials(deepcopy=False)
        lines += [f"  {running_line(t)}" for t in trials if t.state.name == "RUNNING"]
    return "\n".join(lines)


def _finish(study: StudyConfig, spec: TuneSpec, prepared: dict, target: int, export) -> int:
    """Print the summary and write the export; returns 0 when every method is done."""
    status = 0
    bests = []
    for method, (method_study, _) in prepared.items():
        counts = count_trials(method_study)
        best = best_trial(method_study)
        line = (
            f"{'-'.join(method)}: {counts.complete} complete, {counts.pruned} pruned, "
            f"{counts.failed} failed (target {target})"
        )
        if best is not None:
            line += f"; best {spec.objective} {best.value:+.2f} (trial {best.number}): "
            line += format_params(best.params)
            bests.append((best.value, method, best))
        print(line)
        if counts.finished < target:
            status = 1
    if export:
        if not bests:
            print("export: no complete trial yet; nothing written")
            return 1
        written = export_best(study, spec.objective, bests, export)
        print(f"exported the best parameters to {written}")
    return status
