"""``pongexp tune-check``: the tuned values against the defaults, on seeds the tuning never saw.

For one tuned method it builds two grids of the same cells (the method × the fresh seeds), one
with the study's ``[run]`` values (``{study}-check-default``) and one with the best trial's
values applied (``{study}-check-tuned``), runs whatever of them is not finished yet (through the
grid's queue: crash-safe, ``--workers`` in parallel), plays the test games of every registered
model (cached in its run, as the report does) and writes ``check.md``, ``check.csv`` (one row a
run), ``check_arms.csv`` (mean and IQM with seed-stratified bootstrap CIs per arm) and
``check.png`` (each run's test games).

The budget is the tuning's (``[tune]`` total_steps or episodes: what the trials optimised)
unless ``steps`` is given. The test: one-sided Mann-Whitney U over the pooled test games
(direction by the means, as the report's), with the probability of improvement.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pongexp import stats
from pongexp.campaign.storage import StorageError
from pongexp.config import ConfigError, StudyConfig
from pongexp.tune.config import TuneSpec, parse_tune_table
from pongexp.tune.study import best_trial, format_params, load_method_study, optuna_study_name

ARMS = ("default", "tuned")


@dataclass
class CheckPlan:
    """The two grids of a check and where their values came from."""

    method: tuple[str, str]
    tuned: dict  # the best trial's parameters
    default: dict  # the same fields' [run] values
    trial: int
    value: float
    studies: dict[str, StudyConfig]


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


def plan_check(
    study: StudyConfig,
    seeds: list[int],
    storage: str | None = None,
    method: str | None = None,
    steps: int | None = None,
) -> CheckPlan:
    """The default and tuned grids of ``study``'s best trial on ``seeds``; one-line errors
    for seeds the trials used, a method not tuned, or a study without a complete trial."""
    spec = parse_tune_table(study)
    algorithm, memory = _method(spec, method)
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
    tuned = dict(best.params)
    return CheckPlan((algorithm, memory), tuned, default, best.number, best.value, studies)


def gather(plan: CheckPlan, *, games: int, seed: int, tracking_uri: str | None, progress=print):
    """Every registered model of both grids with its test games (played once, then cached)."""
    from pongexp.report.models import find_models, test_rewards
    from pongexp.tracking.store import mlflow_client
    from pongexp.tracking.store_setup import init_store

    uri = init_store(tracking_uri)
    client = mlflow_client(uri)
    models = []
    for arm, s in plan.studies.items():
        seeds = {c.seed for c in s.cells()}  # an earlier check's other seeds are not this one's
        found = [m for m in find_models(client, s.name) if m.seed in seeds]
        for m in found:
            test_rewards(client, m, games=games, seed=seed, uri=uri, replay=False)
            how = "cached" if m.eval_seconds is None else f"played in {m.eval_seconds:.1f} s"
            mean = m.rewards.mean()
            progress(f"{arm} seed {m.seed}: {len(m.rewards)} games {how}, mean {mean:+.2f}")
            m.method = arm
            models.append(m)
    missing = [
        f"{arm} seed {c.seed}"
        for arm, s in plan.studies.items()
        for c in s.cells()
        if not any(m.method == arm and m.seed == c.seed for m in models)
    ]
    if missing:
        raise StorageError(f"no registered model for {', '.join(missing)} (run the check again)")
    return models


def _plot(models, path: Path) -> Path:
    """Each model's test rewards as a box with its games beside, tuned against default."""
    from pongexp.report.figures import png

    colors = {"default": "tab:gray", "tuned": "tab:blue"}

    def draw(fig, ax) -> None:
        ax.boxplot([m.rewards for m in models], widths=0.5, showfliers=False)
        rng = np.random.default_rng(0)
        for i, m in enumerate(models, 1):
            jitter = rng.uniform(-0.15, 0.15, len(m.rewards))
            ax.scatter(i + jitter, m.rewards, s=8, alpha=0.5, color=colors[m.method])
        labels = [f"{m.method}\nseed {m.seed}" for m in models]
        ax.set_xticks(range(1, len(models) + 1), labels)
        ax.set_ylabel("test game reward")
        ax.set_title("tuned against default values, fresh seeds")
        ax.grid(axis="y", alpha=0.3)

    path.write_bytes(png(draw, figsize=(1.2 * len(models) + 2.5, 4.0)))
    return path


def write_check(plan: CheckPlan, models, out: Path) -> list[Path]:
    """check.md, check.csv, check_arms.csv and check.png into ``out``."""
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
    pooled = {arm: np.concatenate([m.rewards for m in models if m.method == arm]) for arm in ARMS}
    test = stats.mann_whitney_one_sided(pooled["tuned"], pooled["default"])
    better = "tuned" if test["better"] == "x" else "default"
    files = [out / "check.csv", out / "check_arms.csv"]
    runs.to_csv(files[0], index=False)
    arms.to_csv(files[1], index=False)
    files.append(_plot(models, out / "check.png"))
    algorithm, memory = plan.method
    lines = [
        f"# Tuned against default values: {algorithm}-{memory}",
        "",
        f"Tuned: trial {plan.trial} ({format_params(plan.tuned)}; tuning value "
        f"{plan.value:+.3f}). Default: {format_params(plan.default)}.",
        "",
        "| arm | seeds | games | mean [95% CI] | IQM [95% CI] |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in arms.itertuples():
        lines.append(
            f"| {r.arm} | {r.seeds} | {r.games} | {r.mean:+.2f} [{r.mean_ci_low:+.2f}, "
            f"{r.mean_ci_high:+.2f}] | {r.iqm:+.2f} [{r.iqm_ci_low:+.2f}, {r.iqm_ci_high:+.2f}] |"
        )
    lines += ["", "| arm | seed | model | games | mean | IQM |", "|" + " --- |" * 6]
    lines += [
        f"| {r.arm} | {r.seed} | {r.model} | {r.games} | {r.mean:+.2f} | {r.iqm:+.2f} |"
        for r in runs.itertuples()
    ]
    lines += [
        "",
        f"One-sided Mann-Whitney U over the pooled test games: {better} is better, "
        f"p = {test['p']:.3g}, P(tuned > default) = "
        f"{stats.probability_of_improvement(pooled['tuned'], pooled['default']):.3f}.",
        "",
        "![test games](check.png)",
    ]
    (out / "check.md").write_text("\n".join(lines) + "\n")
    return [out / "check.md", *files]
