"""A trial's seeds trained at once, one child process each; the pruner judges their mean.

With ``seeds_per_trial = N > 1`` the worker that takes a trial starts N child processes
(``spawn``), each training one seed in its own MLflow run (nested under the method's parent
run, named ``trial-NNN-sSEED``) on ``threads // N`` torch threads, so one trial uses the
worker's cores. The worker is the only process that talks to Optuna; a child sends it, over
a queue, its run id, its progress, its curve points (the objective's value so far at each
evaluation or episode) and how it ended. ``MeanReporter`` reports at step k the mean of the
seeds' values at k once every seed has reached k, and when the pruner stops the trial the
worker sets the shared stop step: each child reads it after every episode and evaluation and
ends its run KILLED, tagged ``pongexp.pruned`` (a seed that had finished already is marked
so too). A child also stops, its run KILLED and resumable, when its worker is gone.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import queue
from dataclasses import dataclass
from typing import Any

from pongexp.agent.callbacks import Callbacks
from pongexp.campaign.workers import STOP_GRACE_S, failure_reason
from pongexp.config import RunConfig
from pongexp.runtime import StopTraining, Terminated, TrainingDiverged, stop_signals
from pongexp.tracking.store import TAG, log_tags, mlflow_client
from pongexp.tune.config import TuneSpec

POLL_S = 1.0  # how often the worker looks at its children while no message comes
DEAD_POLLS = 3  # polls a child may be seen dead before its last message is given up on


class MeanReporter:
    """Report the mean over a trial's seeds of their objective so far, at each step every
    seed has reached (step: the scheduled agent step of an evaluation for ``eval_curve``,
    else the episode index), and ask the pruner. Optuna's pruners compare trials at equal
    steps, so a step only some seeds reached is not reported (yet)."""

    def __init__(self, trial, seeds: int, unit: str):
        self.trial, self.unit = trial, unit
        self.curves: list[dict[int, float]] = [{} for _ in range(seeds)]
        self.reported: set[int] = set()
        self.pruned_at: int | None = None

    def add(self, index: int, points: dict[int, float]) -> int | None:
        """Seed ``index``'s new points; returns the step the trial is pruned at, or None."""
        self.curves[index].update(points)
        common = set.intersection(*(set(c) for c in self.curves)) - self.reported
        for step in sorted(common):
            if self.pruned_at is not None or (self.reported and step < max(self.reported)):
                continue
            mean = sum(c[step] for c in self.curves) / len(self.curves)
            self.trial.report(mean, step=step)
            self.reported.add(step)
            if self.trial.should_prune():
                self.pruned_at = step
                self.trial.set_user_attr("pruned_at", f"{self.unit} {step:,}")
        return self.pruned_at


class _Attrs:
    """What a child's training code writes on ``trial`` (progress, error), sent to the worker."""

    def __init__(self, messages, index: int):
        self.messages, self.index = messages, index

    def set_user_attr(self, key: str, value: Any) -> None:
        self.messages.put(("attr", self.index, (key, value)))


class _ChildReporter(Callbacks):
    """A child's ``Reporter``: sends its curve points to the worker and stops when the worker
    pruned the trial (the shared stop step) or is gone."""

    def __init__(self, index: int, spec: TuneSpec, every: int, messages, stop_step, parent: int):
        self.index, self.spec, self.every = index, spec, every
        self.messages, self.stop_step, self.parent = messages, stop_step, parent
        self.unit = "step" if spec.objective == "eval_curve" else "episode"
        self.pruned_at: tuple[str, int] | None = None

    def _check(self) -> None:
        if os.getppid() != self.parent:  # the worker died: end the run KILLED, resumable
            raise Terminated("the trial's worker is gone")
        step = self.stop_step.value
        if step >= 0:
            self.pruned_at = (f"{TAG}pruned_at_{self.unit}", step)
            raise StopTraining(f"pruned at {self.unit} {step} (the mean of the trial's seeds)")

    def on_episode(self, index: int, rewards: list[float]) -> None:
        from pongexp.tune.objective import training_value

        if self.spec.objective != "eval_curve" and not (index + 1) % self.spec.report_every:
            if rewards:
                value = training_value(rewards, self.spec.last_k)
                self.messages.put(("points", self.index, {index: value}))
        self._check()

    def on_eval(self, evals: list[tuple[int, float]]) -> None:
        from pongexp.tune.objective import curve_value, eval_step

        if self.spec.objective == "eval_curve":
            points = {
                eval_step(evals[: i + 1], self.every): curve_value(evals[: i + 1])
                for i in range(len(evals))
            }
            self.messages.put(("points", self.index, points))
        self._check()


def _child(
    index: int,
    cfg: RunConfig,
    spec: TuneSpec,
    tracking_uri: str,
    tags: dict[str, Any],
    name: str,
    messages,
    stop_step,
    parent: int,
) -> None:
    """Train one seed of a trial (a child process) and send how it ended."""
    import optuna

    from pongexp.tune.trial import TrialTracker, _train_seed

    try:
        on_run = lambda run_id: messages.put(("run", index, run_id))  # noqa: E731
        tracker = TrialTracker(cfg, tracking_uri, tags, name, on_run)
        reporter = _ChildReporter(index, spec, cfg.eval_every, messages, stop_step, parent)
        value, result = _train_seed(_Attrs(messages, index), spec, cfg, tracker, reporter)
        done = {"value": value, "run_id": result.run_id}
        messages.put(("done", index, done | {"steps": result.steps, "episodes": result.episodes}))
    except optuna.TrialPruned:
        messages.put(("pruned", index, None))
    except KeyboardInterrupt as e:
        messages.put(("interrupted", index, str(e) or "interrupted"))
    except Exception as e:  # noqa: BLE001 - the worker records it on the trial
        messages.put(("error", index, (type(e).__name__, failure_reason(e))))


@dataclass
class SeedResult:
    """One seed's finished run: its objective value, run id, agent steps and episodes."""

    value: float
    run_id: str
    steps: int
    episodes: int


@contextlib.contextmanager
def _omp_threads(threads: int):
    """``OMP_NUM_THREADS`` for the children started inside (spawn copies the environment)."""
    before = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = before


def _mark_pruned(client, run_id: str, unit: str, step: int) -> None:
    """A seed that finished before its trial was pruned: its run ends KILLED, tagged pruned."""
    log_tags(
        client,
        run_id,
        {
            f"{TAG}pruned": "true",
            f"{TAG}pruned_at_{unit}": step,
            f"{TAG}stopped": f"pruned at {unit} {step} (the mean of the trial's seeds)",
        },
    )
    client.set_terminated(run_id, status="KILLED")


def _stop(procs, *, forward: bool = True, grace_s: float = STOP_GRACE_S) -> None:
    """Stop the children still running, as ``campaign.workers.stop`` stops workers: each ends
    its run KILLED, resumable. ``forward`` False: they had the Ctrl-C too (one process group)
    and get ``grace_s`` to end on their own first; then SIGTERM, then SIGKILL."""
    if not forward:
        for p in procs:
            p.join(grace_s)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(grace_s)
        if p.is_alive():
            p.kill()
            p.join()


class _Seeds:
    """What the worker knows of a trial's children: how each ended, and what they send."""

    def __init__(self, trial, procs, seeds: list[int], reporter: MeanReporter, stop_step):
        self.trial, self.procs, self.seeds = trial, procs, seeds
        self.reporter, self.stop_step = reporter, stop_step
        self.outcomes: dict[int, tuple[str, Any]] = {}
        self.dead: dict[int, int] = {}

    def handle(self, kind: str, i: int, payload: Any) -> None:
        """One message of child ``i``."""
        if kind == "run":
            if i == 0:  # the first seed's run stands for the trial (the parent's best run)
                self.trial.set_user_attr("run_id", payload)
        elif kind == "attr":
            key, value = payload
            if key != "progress" or i == 0:  # one seed's progress is the trial's
                self.trial.set_user_attr(key, value)
        elif kind == "points":
            step = self.reporter.add(i, payload)
            if step is not None and self.stop_step.value < 0:
                self.stop_step.value = step
        else:
            self.outcomes[i] = (kind, payload)
            if kind in ("error", "interrupted"):  # the trial cannot end well: stop the rest
                _stop([p for j, p in enumerate(self.procs) if j not in self.outcomes])

    def check_dead(self) -> None:
        """A child gone without a word (killed): its seed failed."""
        for i, p in enumerate(self.procs):
            if i not in self.outcomes and not p.is_alive():
                self.dead[i] = self.dead.get(i, 0) + 1
                if self.dead[i] >= DEAD_POLLS:  # its last message had time to arrive
                    reason = f"the process of seed {self.seeds[i]} exited ({p.exitcode})"
                    self.outcomes[i] = ("error", ("RuntimeError", reason))

    def collect(self, messages) -> None:
        """Handle the children's ``messages`` until each has ended; on the way out (Ctrl-C
        or SIGTERM included) every child still running is stopped."""
        try:
            with stop_signals():  # SIGTERM to the worker: its seeds stop, the trial re-queued
                while len(self.outcomes) < len(self.procs):
                    try:
                        self.handle(*messages.get(timeout=POLL_S))
                    except queue.Empty:
                        self.check_dead()
        except KeyboardInterrupt as e:
            _stop(self.procs, forward=isinstance(e, Terminated))
            raise
        finally:
            for p in self.procs:
                p.join(5.0)  # each sent how it ended: it exits
            _stop(self.procs)

    def results(self, tracking_uri: str) -> list[SeedResult]:
        """Each seed's result, once the seeds' curves are on the trial; raises as
        ``train_seeds_at_once`` says when a seed failed or was interrupted, or when pruned."""
        import optuna

        from pongexp.tune.objective import NoResult

        outcomes, reporter = self.outcomes, self.reporter
        curves = {
            str(seed): sorted(c.items())
            for seed, c in zip(self.seeds, reporter.curves, strict=True)
        }
        self.trial.set_user_attr("seed_curves", curves)
        errors = [p for kind, p in outcomes.values() if kind == "error"]
        if errors:
            name, reason = errors[0]
            self.trial.set_user_attr("error", reason)
            error = {"TrainingDiverged": TrainingDiverged, "NoResult": NoResult}.get(name)
            raise (error or RuntimeError)(reason)
        if any(kind == "interrupted" for kind, _ in outcomes.values()):
            raise KeyboardInterrupt
        if reporter.pruned_at is not None:
            client = mlflow_client(tracking_uri)
            for kind, payload in outcomes.values():
                if kind == "done":
                    _mark_pruned(client, payload["run_id"], reporter.unit, reporter.pruned_at)
            raise optuna.TrialPruned(f"pruned at {reporter.unit} {reporter.pruned_at}")
        return [SeedResult(**outcomes[i][1]) for i in range(len(self.procs))]


def _start_children(
    ctx, children: list[tuple[Any, ...]], *, names: list[str], threads: int
) -> list:
    """Start a ``_child`` process for each tuple of arguments, named ``names``, on
    ``threads`` OMP threads each."""
    procs = []
    with _omp_threads(threads):
        for args, name in zip(children, names, strict=True):
            procs.append(ctx.Process(target=_child, args=args, name=name))
            procs[-1].start()
    return procs


def train_seeds_at_once(
    trial,
    spec: TuneSpec,
    cfgs: list[RunConfig],
    tracking_uri: str,
    tags: list[dict[str, Any]],
    names: list[str],
) -> list[SeedResult]:
    """Train the runs ``cfgs`` (one per seed) of ``trial`` at once, one child process each;
    report the mean of their curves to Optuna and prune them together. Returns each seed's
    result; raises ``optuna.TrialPruned`` when pruned, the first failure's TrainingDiverged
    or NoResult (RuntimeError for another) when a seed failed (the others are stopped), and
    KeyboardInterrupt when a seed was interrupted."""
    ctx = multiprocessing.get_context("spawn")
    messages = ctx.Queue()
    stop_step = ctx.Value("q", -1)
    unit = "step" if spec.objective == "eval_curve" else "episode"
    reporter = MeanReporter(trial, len(cfgs), unit)
    parent = os.getpid()
    children = [
        (i, cfg, spec, tracking_uri, tags[i], names[i], messages, stop_step, parent)
        for i, cfg in enumerate(cfgs)
    ]
    procs = _start_children(ctx, children, names=names, threads=max(1, cfgs[0].torch_threads))
    seeds = _Seeds(trial, procs, [c.seed for c in cfgs], reporter, stop_step)
    seeds.collect(messages)
    return seeds.results(tracking_uri)
