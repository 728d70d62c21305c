"""``pongexp tune-check``: the tuned values against the defaults, on seeds the tuning never saw.

For one tuned method it builds two grids of the same cells (the method × the fresh seeds), one
with the study's ``[run]`` values (``{study}-check-default``) and one with the best trial's
values applied (``{study}-check-tuned``), runs whatever of them is not finished yet (through the
grid's queue: crash-safe, ``--workers`` in parallel), plays the test games of every registered
model (cached in its run, as the report does) and writes ``check.md``, ``check.csv`` (one row a
run), ``check_arms.csv`` (mean and IQM with seed-stratified bootstrap CIs per arm),
``check_tests.csv`` (the tests) and ``check.png`` (each run's test games).

With ``against`` (another study, e.g. the study the tuning serves) the default arm is not
trained: it is that study's own runs of the method on the seeds, which must be the runs the
default grid would train (the same values in every field); ``beside`` adds that study's
runs of other methods as arms of their own (``DQN+LSTM``: whether a lead survives the tuning).

The budget is the tuning's (``[tune]`` total_steps or episodes: what the trials optimised)
unless ``steps`` is given. The tests, for every pair of arms: one-sided Mann-Whitney U over
the pooled test games and, from ``stats.MIN_SEEDS`` seeds per arm, over the seeds' means
(direction by the means, Bonferroni and Holm, as the report's), with the probability of
improvement over games and over seeds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from pongexp import stats
from pongexp.campaign.storage import StorageError
from pongexp.config import FIELDS, LABELS, METHODS, ConfigError, StudyConfig
from pongexp.tune.config import TuneSpec, parse_tune_table
from pongexp.tune.study import best_trial, format_params, load_method_study, optuna_study_name

if TYPE_CHECKING:
    from pongexp.report.models import ModelEntry


@dataclass(frozen=True)
class Arm:
    """One arm of a check: the study whose registered models it is, and their method."""

    name: str  # "default", "tuned", or a method's label for an arm beside them
    study: str
    method: tuple[str, str]
    trained: bool  # trained by the check (a grid of ``CheckPlan.studies``), else ``against``'s


@dataclass
class CheckPlan:
    """The grids a check trains, its arms, and where their values came from."""

    method: tuple[str, str]
    tuned: dict  # the best trial's parameters
    default: dict  # the same fields' [run] values
    trial: int
    value: float
    studies: dict[str, StudyConfig]  # by arm: the grids the check trains
    arms: list[Arm]


def parse_seeds(text: str) -> list[int]:
    """``"100,101"`` -> [100, 101]; a ConfigError (one line) for anything else."""
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ConfigError(f"--seeds: {text!r} is not a comma-separated list of integers") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ConfigError(f"--seeds: {text!r} must name distinct seeds >= 0")
    return seeds


def _method(spec: TuneSpec, method: str | None) -> tuple[str, str]:
    labels = {"-".join(m): m for m in spec.methods}
    if method is None:
        if len(labels) > 1:
            raise ConfigError(
                f"--method: [tune] tunes {len(labels)} methods ({', '.join(labels)}); name one"
            )
        return spec.methods[0]
    if method not in labels:
        raise ConfigError(f"--method: {method!r} is not tuned here (one of {', '.join(labels)})")
    return labels[method]


def parse_methods(text: str) -> list[tuple[str, str]]:
    """``"dqn-lstm,sarsa-none"`` -> [("dqn", "lstm"), ("sarsa", "none")]; a ConfigError (one
    line) for a name that is not a method."""
    names = {"-".join(m): m for m in METHODS}
    out = []
    for name in (n.strip() for n in text.split(",") if n.strip()):
        if name not in names:
            raise ConfigError(f"--beside: {name!r} is not a method (one of {', '.join(names)})")
        out.append(names[name])
    return out


def _check_against(
    against: StudyConfig, default: StudyConfig, methods: list[tuple[str, str]]
) -> None:
    """A one-line ConfigError unless ``against`` has every cell of ``default`` with the same
    values in every field but the study, and the cells of ``methods`` on the same seeds."""
    cells = {(c.algorithm, c.memory, c.seed): c for c in against.cells()}
    for c in default.cells():
        for m in [(c.algorithm, c.memory), *methods]:
            if (*m, c.seed) not in cells:
                raise ConfigError(
                    f"--against: study {against.name!r} has no run of {'-'.join(m)} "
                    f"on seed {c.seed}"
                )
        theirs = cells[(c.algorithm, c.memory, c.seed)]
        differ = [f for f in FIELDS if f != "study" and getattr(c, f) != getattr(theirs, f)]
        if differ:
            raise ConfigError(
                f"--against: the {c.algorithm}-{c.memory} runs of study {against.name!r} "
                f"are not the default arm's: {', '.join(differ)} differ"
            )


def plan_check(
    study: StudyConfig,
    seeds: list[int],
    storage: str | None = None,
    method: str | None = None,
    steps: int | None = None,
    *,
    against: StudyConfig | None = None,
    beside: list[tuple[str, str]] | None = None,
) -> CheckPlan:
    """The default and tuned grids of ``study``'s best trial on ``seeds`` (the default arm
    from ``against``'s runs where given, and ``beside`` methods of it as arms); one-line
    errors for seeds the trials used, a method not tuned, runs of ``against`` that are not the
    default arm's, or a study without a complete trial."""
    spec = parse_tune_table(study)
    algorithm, memory = _method(spec, method)
    if beside and against is None:
        raise ConfigError("--beside: names methods of the --against study; give --against")
    if (algorithm, memory) in (beside or []):
        raise ConfigError(f"--beside: {algorithm}-{memory} is the default arm already")
    run = study.run_config()
    base_seed = run.seed
    used = set(spec.trial_seeds(base_seed))
    if used & set(seeds):
        raise ConfigError(
            f"--seeds: {sorted(used & set(seeds))} trained the tuning trials; pick fresh seeds"
        )
    name = optuna_study_name(study.name, algorithm, memory)
    method_study = load_method_study(storage, name)
    best = best_trial(method_study)
    if best is None:
        raise StorageError(f"{name}: no complete trial yet, so nothing to check")
    budget = {"total_steps": steps, "episodes": 0} if steps else dict(spec.budget)
    base = {**study.base, **budget}
    default = {k: getattr(run, k) for k in best.params}
    axes = {"algorithm": [algorithm], "memory": [memory], "seed": list(seeds)}
    studies = {
        arm: StudyConfig(name=f"{study.name}-check-{arm}", base={**base, **values}, axes=axes)
        for arm, values in (("default", {}), ("tuned", best.params))
    }
    for s in studies.values():
        s.cells()  # both grids must be valid before anything runs
    arms = [Arm(arm, s.name, (algorithm, memory), trained=True) for arm, s in studies.items()]
    if against is not None:
        _check_against(against, studies.pop("default"), beside or [])
        arms[0] = Arm("default", against.name, (algorithm, memory), trained=False)
        arms += [Arm(LABELS[m], against.name, m, trained=False) for m in beside or []]
    tuned = dict(best.params)
    return CheckPlan((algorithm, memory), tuned, default, best.number, best.value, studies, arms)


def _registered(
    plan: CheckPlan, client
) -> tuple[list[tuple[Arm, ModelEntry]], list[tuple[Arm, int]]]:
    """Every arm's registered models on the check's seeds, as (arm, model), and the
    (arm, seed) pairs without one."""
    from pongexp.report.models import find_models

    seeds = sorted({c.seed for s in plan.studies.values() for c in s.cells()})
    registered = {study: find_models(client, study) for study in {a.study for a in plan.arms}}
    models, missing = [], []
    for arm in plan.arms:
        found = [m for m in registered[arm.study] if m.method == LABELS[arm.method]]
        for want in seeds:  # an earlier check's other seeds are not this one's
            mine = [m for m in found if m.seed == want]
            if not mine:
                missing.append((arm, want))
            models += [(arm, m) for m in mine]
    return models, missing


def _missing_against(missing: list[tuple[Arm, int]]) -> None:
    """A one-line StorageError for the first seed whose ``against`` model is not here."""
    for arm, want in missing:
        if not arm.trained:
            raise StorageError(
                f"study {arm.study!r} has no registered {'-'.join(arm.method)} model of seed "
                f"{want} in this store: import its archive first (pongexp import DIR)"
            )


def check_against_models(plan: CheckPlan, tracking_uri: str | None) -> None:
    """Before anything trains: a one-line StorageError where a seed of an arm the check does
    not train (``against``'s runs) has no registered model in the store."""
    from pongexp.tracking.store import mlflow_client
    from pongexp.tracking.store_setup import init_store

    if all(arm.trained for arm in plan.arms):
        return
    _missing_against(_registered(plan, mlflow_client(init_store(tracking_uri)))[1])


def gather(plan: CheckPlan, *, games: int, seed: int, tracking_uri: str | None, progress=print):
    """Every registered model of every arm on the check's seeds with its test games (played
    once, then cached); a one-line StorageError for a seed of an arm without one."""
    from pongexp.report.models import test_rewards
    from pongexp.tracking.store import mlflow_client
    from pongexp.tracking.store_setup import init_store

    uri = init_store(tracking_uri)
    client = mlflow_client(uri)
    models, missing = _registered(plan, client)
    trained = [f"{arm.name} seed {want}" for arm, want in missing if arm.trained]
    if trained:
        raise StorageError(f"no registered model for {', '.join(trained)} (run the check again)")
    _missing_against(missing)
    for arm, m in models:
        test_rewards(client, m, games=games, seed=seed, uri=uri, replay=False)
        how = "cached" if m.eval_seconds is None else f"played in {m.eval_seconds:.1f} s"
        progress(
            f"{arm.name} seed {m.seed}: {len(m.rewards)} games {how}, mean {m.rewards.mean():+.2f}"
        )
        m.method = arm.name
    return [m for _, m in models]


def check_tests(models, alpha: float = 0.05) -> pd.DataFrame:
    """For every pair of arms (in the models' order): ``stats.pairwise_tests`` over the pooled
    test games, then the same one-sided test over the seeds' mean rewards in the games'
    direction (``seed_p``, Bonferroni and Holm over the pairs; NaN and None with fewer than
    ``stats.MIN_SEEDS`` seeds in an arm) and P(better > worse) over the seeds."""
    from pongexp.report.tables import method_samples

    pooled, seeds = method_samples(models)
    table = stats.pairwise_tests(pooled, alpha)
    pairs = list(zip(table["better"], table["worse"], strict=True))
    enough = min(len(v) for v in seeds.values()) >= stats.MIN_SEEDS
    seed_p = [stats.mann_whitney_less(seeds[w], seeds[b]) if enough else np.nan for b, w in pairs]
    table["seed_p"] = seed_p
    table["seed_reject_bonferroni"] = stats.bonferroni(seed_p, alpha)[1] if enough else None
    table["seed_reject_holm"] = stats.holm(seed_p, alpha) if enough else None
    table["seed_prob_improvement"] = [
        stats.probability_of_improvement(seeds[b], seeds[w]) for b, w in pairs
    ]
    return table


def _plot(models, path: Path) -> Path:
    """Each model's test rewards as a box with its games beside, arm by arm."""
    from pongexp.report.figures import png

    palette = ["tab:gray", "tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"]
    names = list(dict.fromkeys(m.method for m in models))
    colors = {name: palette[i % len(palette)] for i, name in enumerate(names)}

    def draw(fig, ax) -> None:
        ax.boxplot([m.rewards for m in models], widths=0.5, showfliers=False)
        rng = np.random.default_rng(0)
        for i, m in enumerate(models, 1):
            jitter = rng.uniform(-0.15, 0.15, len(m.rewards))
            ax.scatter(i + jitter, m.rewards, s=8, alpha=0.5, color=colors[m.method])
        labels = [f"{m.method}\nseed {m.seed}" for m in models]
        ax.set_xticks(range(1, len(models) + 1), labels)
        ax.set_ylabel("test game reward")
        ax.set_title(" against ".join(names))
        ax.grid(axis="y", alpha=0.3)

    path.write_bytes(png(draw, figsize=(1.2 * len(models) + 2.5, 4.0)))
    return path


def write_check(plan: CheckPlan, models, out: Path) -> list[Path]:
    """check.md, check.csv, check_arms.csv, check_tests.csv and check.png into ``out``."""
    from pongexp.report.tables import confidence_table
    from pongexp.stats import iqm

    out.mkdir(parents=True, exist_ok=True)
    runs = pd.DataFrame(
        [
            {
                "arm": m.method,
                "seed": m.seed,
                "model": f"{m.name}/{m.version}",
                "games": len(m.rewards),
                "mean": float(m.rewards.mean()),
                "iqm": iqm(m.rewards),
            }
            for m in models
        ]
    )
    arms = confidence_table(models).rename(columns={"method": "arm"})
    tests = check_tests(models)
    files = [out / "check.csv", out / "check_arms.csv", out / "check_tests.csv"]
    runs.to_csv(files[0], index=False)
    arms.to_csv(files[1], index=False)
    tests.to_csv(files[2], index=False)
    files.append(_plot(models, out / "check.png"))
    (out / "check.md").write_text("\n".join(_check_page(plan, runs, arms, tests)) + "\n")
    return [out / "check.md", *files]


def _check_page(
    plan: CheckPlan, runs: pd.DataFrame, arms: pd.DataFrame, tests: pd.DataFrame
) -> list[str]:
    """The lines of check.md: the values, each arm with its CIs, each run, the tests."""
    algorithm, memory = plan.method
    where = {a.name: f" (the runs of study {a.study})" for a in plan.arms if not a.trained}
    lines = [
        f"# Tuned against default values: {algorithm}-{memory}",
        "",
        f"Tuned: trial {plan.trial} ({format_params(plan.tuned)}; tuning value "
        f"{plan.value:+.3f}). Default: {format_params(plan.default)}{where.get('default', '')}.",
        *[f"{a.name}: the runs of study {a.study}." for a in plan.arms[2:]],
        "",
        "| arm | seeds | games | mean [95% CI over games] [over seeds] | IQM [95% CI over games] |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in arms.itertuples():
        seed_ci = (
            ""
            if np.isnan(r.mean_seed_ci_low)
            else f" [{r.mean_seed_ci_low:+.2f}, {r.mean_seed_ci_high:+.2f}]"
        )
        lines.append(
            f"| {r.arm} | {r.seeds} | {r.games} | {r.mean:+.2f} [{r.mean_ci_low:+.2f}, "
            f"{r.mean_ci_high:+.2f}]{seed_ci} | {r.iqm:+.2f} [{r.iqm_ci_low:+.2f}, "
            f"{r.iqm_ci_high:+.2f}] |"
        )
    lines += ["", "| arm | seed | model | games | mean | IQM |", "|" + " --- |" * 6]
    lines += [
        f"| {r.arm} | {r.seed} | {r.model} | {r.games} | {r.mean:+.2f} | {r.iqm:+.2f} |"
        for r in runs.itertuples()
    ]
    lines += [
        "",
        "One-sided Mann-Whitney U, direction by the means, Bonferroni and Holm over the pairs: "
        "over the pooled test games, and over the seeds' means (from "
        f"{stats.MIN_SEEDS} seeds per arm). P(improvement): P(better > worse) + 0.5 P(tie).",
        "",
        "| better | worse | means | p (games) | reject | P(improvement), games "
        "| p (seeds) | reject | P(improvement), seeds |",
        "|" + " --- |" * 9,
    ]
    for r in tests.itertuples():
        means = (r.mean_a, r.mean_b) if r.better == r.a else (r.mean_b, r.mean_a)
        seed = "not run" if np.isnan(r.seed_p) else f"{r.seed_p:.3g}"
        seed_reject = (
            "" if np.isnan(r.seed_p) else _verdict(r.seed_reject_bonferroni, r.seed_reject_holm)
        )
        lines.append(
            f"| {r.better} | {r.worse} | {means[0]:+.2f}, {means[1]:+.2f} | {r.p:.3g} | "
            f"{_verdict(r.reject_bonferroni, r.reject_holm)} | {r.prob_improvement:.3f} | "
            f"{seed} | {seed_reject} | {r.seed_prob_improvement:.3f} |"
        )
    return [*lines, "", "![test games](check.png)"]


def _verdict(bonferroni: bool, holm: bool) -> str:
    """A test's verdict under both corrections, in a word or two."""
    if bonferroni:
        return "yes"
    return "Holm only" if holm else "no"
