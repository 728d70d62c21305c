"""``pongexp tune-report``: what a tuning study found, as figures, CSVs and a page.

For each method of the study file's ``[tune]`` table it reads the Optuna study
``{study}:tune:{algorithm}-{memory}`` (read only) and writes, prefixed ``{algorithm}-{memory}-``:

    trials.csv         every trial: number, state, value, parameters, last reported value
    history.png        the optimization history (value by trial, best so far)
    curves.png         each trial's intermediate values (the curve pruning judged: with
                       several seeds per trial, the mean of theirs)
    seed-curves.png    several seeds per trial: each trial's curve per seed, thin, and
                       their mean, thick (one colour per trial)
    slices.png         value against each parameter
    importances.png    fANOVA parameter importances (seeded; the numbers of importances.csv)

and ``tune.md`` with the counts, the best trial, the enqueued defaults' value and the table of
the best trials. Figures that need complete trials (slices, importances: at least two with
different values) are left out, and the page says so, until there are enough.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import pandas as pd

from pongexp.campaign.storage import resolve_storage
from pongexp.config import StudyConfig
from pongexp.report.files import markdown_table
from pongexp.tune.config import parse_tune_table
from pongexp.tune.study import (
    best_trial,
    count_trials,
    format_params,
    load_method_study,
    optuna_study_name,
)


def trials_table(method_study) -> pd.DataFrame:
    """One row per trial: number, state, value, each parameter, the last intermediate value
    and the step it was reported at, the run time in seconds, and with several seeds per
    trial each seed's value (``value_s{seed}``)."""
    rows = []
    for t in method_study.get_trials(deepcopy=False):
        seeds, values = t.user_attrs.get("seeds", []), t.user_attrs.get("seed_values", [])
        per_seed = dict(zip(seeds, values, strict=False))
        last_step = max(t.intermediate_values, default=None)
        seconds = None
        if t.datetime_start and t.datetime_complete:
            seconds = (t.datetime_complete - t.datetime_start).total_seconds()
        rows.append(
            {
                "number": t.number,
                "state": t.state.name,
                "value": t.value,
                **t.params,
                "last_step": last_step,
                "last_intermediate": t.intermediate_values.get(last_step),
                "seconds": seconds,
                **{f"value_s{seed}": v for seed, v in per_seed.items()},
            }
        )
    return pd.DataFrame(rows)


def seed_curves(method_study) -> dict[int, dict[str, list[tuple[int, float]]]]:
    """Per trial with several seeds, each seed's curve (its objective so far, by step: the
    values whose mean was reported); {} for a study of one seed per trial."""
    out = {}
    for t in method_study.get_trials(deepcopy=False):
        curves = t.user_attrs.get("seed_curves")
        if isinstance(curves, dict) and len(curves) > 1:
            out[t.number] = {
                str(seed): [(int(step), float(v)) for step, v in points]
                for seed, points in curves.items()
            }
    return out


def _seed_curves_figure(curves: dict, path: Path) -> Path:
    """Each trial's curve per seed (thin) and their mean where every seed reached (thick)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    cmap = plt.get_cmap("viridis")
    last = max(curves) or 1
    for number, by_seed in curves.items():
        colour = cmap(number / last)
        for points in by_seed.values():
            ax.plot(*zip(*points, strict=True), color=colour, lw=0.7, alpha=0.6)
        common = sorted(set.intersection(*({s for s, _ in p} for p in by_seed.values())))
        if common:
            maps = [dict(p) for p in by_seed.values()]
            mean = [sum(m[s] for m in maps) / len(maps) for s in common]
            ax.plot(common, mean, color=colour, lw=2.0, label=f"trial {number}")
    ax.set_xlabel("step")
    ax.set_ylabel("objective so far")
    ax.set_title("each seed (thin) and their mean (thick), by trial")
    ax.grid(alpha=0.3)
    if len(curves) <= 12:
        ax.legend(fontsize=7)
    return _save(ax, path)


def finished_trials(table: pd.DataFrame) -> pd.DataFrame:
    """The complete trials, best first, then the pruned ones, by the last value they reported
    (Optuna's value of a pruned trial; its ``last_step`` says where it was stopped)."""
    done = table[table.state == "COMPLETE"].sort_values(
        ["value", "number"], ascending=[False, True]
    )
    pruned = table[table.state == "PRUNED"].sort_values(
        ["last_intermediate", "number"], ascending=[False, True]
    )
    return pd.concat([done, pruned]) if len(pruned) else done


def importances(method_study) -> dict[str, float]:
    """fANOVA importances (seeded, so the same trials give the same figures); {} when fewer
    than two complete trials with different values exist."""
    import optuna

    values = {
        t.value for t in method_study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"
    }
    if len(values) < 2:
        return {}
    evaluator = optuna.importance.FanovaImportanceEvaluator(seed=0)
    return dict(optuna.importance.get_param_importances(method_study, evaluator=evaluator))


def _save(ax_or_axes, path: Path, width: float = 7.0) -> Path:
    import matplotlib.pyplot as plt

    first = ax_or_axes.flat[0] if hasattr(ax_or_axes, "flat") else ax_or_axes
    fig = first.get_figure()
    fig.set_size_inches(width, 4.5)
    fig.tight_layout()
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def _slices(method_study, path: Path) -> Path:
    """Value against each parameter of the complete trials, coloured by trial number."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    done = [t for t in method_study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    names = sorted({k for t in done for k in t.params})
    fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names) + 1.2, 3.6), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        have = [t for t in done if name in t.params]
        sc = ax.scatter(
            [t.params[name] for t in have],
            [t.value for t in have],
            c=[t.number for t in have],
            cmap="viridis",
            edgecolors="k",
            linewidths=0.4,
        )
        dist = have[0].distributions[name]
        if getattr(dist, "log", False):
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())  # minor labels overlap
        if hasattr(dist, "low"):  # the whole search space, so one sees where trials fell
            ax.set_xlim(dist.low, dist.high)
        ax.set_xlabel(name)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("objective value")
    fig.colorbar(sc, ax=axes[0].tolist(), label="trial")
    fig.suptitle("value by parameter (complete trials)")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def _bars(weights: dict[str, float], path: Path) -> Path:
    """The importances as horizontal bars, the largest on top (the same numbers as the CSV)."""
    import matplotlib.pyplot as plt

    names = sorted(weights, key=weights.get)
    fig, ax = plt.subplots(figsize=(6, 0.5 * len(names) + 1.5))
    ax.barh(names, [weights[n] for n in names], color="tab:blue")
    for i, n in enumerate(names):
        ax.text(weights[n], i, f" {weights[n]:.2f}", va="center")
    ax.set_xlim(0, 1.1)
    ax.set_xlabel("fANOVA importance (seeded)")
    ax.set_title("parameter importances")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def _enqueued_values(method_study, enqueue) -> list[str]:
    """For each enqueued parameter table, the values of the complete trials that ran it."""
    lines = []
    for table in enqueue:
        params = dict(table)
        values = [
            t.value
            for t in method_study.get_trials(deepcopy=False)
            if t.state.name == "COMPLETE"
            and all(math.isclose(t.params.get(k, math.nan), v) for k, v in params.items())
        ]
        got = ", ".join(f"{v:+.3f}" for v in values) if values else "no complete trial yet"
        lines.append(f"Enqueued ({format_params(params)}): {got}.")
    return lines


def _figures(method_study, prefix: Path, weights: dict[str, float]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import optuna
    from optuna.visualization import matplotlib as ovm

    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    out = [_save(ovm.plot_optimization_history(method_study), Path(f"{prefix}history.png"))]
    trials = method_study.get_trials(deepcopy=False)
    if any(t.intermediate_values for t in trials):
        out.append(_save(ovm.plot_intermediate_values(method_study), Path(f"{prefix}curves.png")))
    curves = seed_curves(method_study)
    if any(any(points for points in c.values()) for c in curves.values()):
        out.append(_seed_curves_figure(curves, Path(f"{prefix}seed-curves.png")))
    if sum(t.state.name == "COMPLETE" for t in trials) >= 2:
        out.append(_slices(method_study, Path(f"{prefix}slices.png")))
    if weights:
        out.append(_bars(weights, Path(f"{prefix}importances.png")))
    return out


def write_tune_report(study: StudyConfig, out: Path, storage: str | None = None) -> list[Path]:
    """Write the tuning report of every method of ``study`` into ``out``; returns the files.
    A StorageError (one line) when the storage holds no tuning study of that name."""
    spec = parse_tune_table(study)
    # every method's study first: a missing one is one line before any file is written
    method_studies = {
        method: load_method_study(storage, optuna_study_name(study.name, *method))
        for method in spec.methods
    }
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    page = [f"# Tuning study `{study.name}`", ""]
    page.append(
        f"Objective `{spec.objective}` (maximized), {spec.seeds_per_trial} seed(s) per trial"
        f"{' (' + ', '.join(map(str, spec.seeds)) + ')' if spec.seeds else ''}, "
        f"budget {', '.join(f'{k} = {v:,}' for k, v in spec.budget) or 'the [run] values'}, "
        f"pruner `{spec.pruner}`; storage `{resolve_storage(storage)}`."
    )
    for method, method_study in method_studies.items():
        label = "-".join(method)
        prefix = out / f"{label}-"
        table = trials_table(method_study)
        table.to_csv(f"{prefix}trials.csv", index=False)
        files.append(Path(f"{prefix}trials.csv"))
        weights = importances(method_study)
        if weights:
            pd.Series(weights, name="importance").rename_axis("param").to_csv(
                f"{prefix}importances.csv"
            )
            files.append(Path(f"{prefix}importances.csv"))
        figures = _figures(method_study, prefix, weights)
        files += figures
        counts = count_trials(method_study)
        page += ["", f"## {label}", ""]
        page.append(
            f"{counts.complete} complete, {counts.pruned} pruned, {counts.failed} failed, "
            f"{counts.running} running, {counts.waiting} waiting."
        )
        best = best_trial(method_study)
        if best is not None:
            params = format_params(best.params)
            page.append(f"Best: trial {best.number}, value {best.value:+.3f} ({params}).")
            page += _enqueued_values(method_study, spec.enqueue)
            page += ["", markdown_table(finished_trials(table))]
        if weights:
            page += [
                "",
                "Importances (fANOVA): " + ", ".join(f"{k} {v:.2f}" for k, v in weights.items()),
            ]
        else:
            page += [
                "",
                "No importances or slices yet: fewer than two complete trials that differ.",
            ]
        page += [""] + [f"![{f.stem}]({f.name})" for f in figures]
    md = out / "tune.md"
    md.write_text("\n".join(page) + "\n")
    return [md, *files]
