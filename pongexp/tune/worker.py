"""The tuning worker: runs trials of each method of a study until it has the finished ones
wanted, and keeps the study's archive as trials end.

Crash safety: ``trials`` counts finished (COMPLETE + PRUNED) trials, so a worker runs only what
is missing; a trial whose worker died on this host, or that was interrupted, is re-queued with
the same params and resumes the same MLflow run (same cell key) from its checkpoint.
"""

from __future__ import annotations

from pongexp.campaign import workqueue
from pongexp.campaign.workers import Stores, serve
from pongexp.config import StudyConfig
from pongexp.runtime import TrainingDiverged
from pongexp.tune.config import TuneSpec, parse_tune_table
from pongexp.tune.objective import NoResult
from pongexp.tune.parent import log_parent, parent_run
from pongexp.tune.study import (
    count_trials,
    open_method_study,
    optuna_study_name,
    sampler,
    trial_line,
)
from pongexp.tune.trial import Surplus, _objective


def prepare_method(
    stores: Stores, study: StudyConfig, spec: TuneSpec, method: tuple[str, str], target: int
):
    """The method's Optuna study (enqueued points added once) and its MLflow parent run."""
    name = optuna_study_name(study.name, *method)
    method_study = open_method_study(stores.storage, name, spec)
    for point in spec.enqueue:
        method_study.enqueue_trial(
            dict(point), user_attrs={workqueue.QUEUED_PARAMS: dict(point)}, skip_if_exists=True
        )
    parent_id = parent_run(stores.client, stores.experiment_id, name, method, spec)
    log_parent(stores.client, parent_id, method_study, target)
    return method_study, parent_id


def run_tune_worker(
    study: StudyConfig,
    stores: Stores,
    target: int,
    threads: int = 0,
    worker_index: int = 0,
    deadline: float | None = None,
    archive: str | None = None,
) -> int:
    """Run trials of each method of ``study`` in turn until it has ``target`` finished ones;
    none starts after ``deadline`` (``campaign.serve``). ``archive``: after each trial that
    ends, the study's runs and Optuna trials are exported there (``tune.keep``).

    Any number of these may run at once, on this machine (journal storage) or on many
    (PostgreSQL). Returns the number of trials this worker ran."""
    import optuna

    spec = parse_tune_table(study)
    max_failures = spec.max_failures or target
    prepared = {m: prepare_method(stores, study, spec, m, target) for m in spec.methods}
    ran = 0
    for method in spec.methods:
        method_study, parent_id = prepared[method]
        objective = _objective(study, spec, method, stores, parent_id, threads, target)
        label = "-".join(method)

        def after_trial(s, trial, parent_id=parent_id, label=label):
            log_parent(stores.client, parent_id, s, target)
            if not trial.user_attrs.get("surplus"):
                print(f"{label}: {trial_line(trial)}", flush=True)
                if archive:
                    keep_archive(study, stores, prepared, archive)

        def more(method_study=method_study, label=label) -> bool:
            optuna.storages.fail_stale_trials(method_study)  # RDB: dead workers' trials re-queued
            workqueue.recover_dead_local(method_study)
            counts = count_trials(method_study)
            if counts.finished + counts.running >= target:
                return False
            if counts.failed >= max_failures:
                print(f"{label}: {counts.failed} failed trials (max_failures); giving up")
                return False
            # seeded by history, so a resumed or repeated study samples reproducibly
            history = len(method_study.get_trials(deepcopy=False))
            method_study.sampler = sampler(spec, history + 7919 * worker_index)
            return True

        catch = (TrainingDiverged, NoResult, Surplus)
        ran += serve(
            method_study,
            objective,
            more=more,
            catch=catch,
            callbacks=[after_trial],
            deadline=deadline,
        ).taken
        log_parent(stores.client, parent_id, method_study, target)
    return ran


def keep_archive(study: StudyConfig, stores: Stores, prepared: dict, archive: str) -> None:
    """Export the study's runs and Optuna trials into ``archive`` (``tune.keep``); a failure
    is one line and tuning goes on (the stores still hold everything)."""
    from pongexp.archive.read import ArchiveError
    from pongexp.tune.keep import keep

    studies = {optuna_study_name(study.name, *m): s for m, (s, _) in prepared.items()}
    try:
        count = keep(study.name, studies, archive, stores.tracking_uri)
    except (ArchiveError, OSError) as e:
        print(f"archive {archive}: not written ({e})", flush=True)
        return
    print(f"archive {archive}: {count} run(s) and the trials kept", flush=True)
