"""The report: registered models -> test games -> statistics -> tables, figures, files, MLflow.

Models are found through the MLflow Model Registry alone: every version of
``pong-{algorithm}-{memory}`` tagged ``pongexp.study = STUDY``. Test rewards of a version are
kept as ``eval/test_rewards-G{games}-S{seed}.json`` on the version's run, so a second report
does not replay them unless ``replay=True``.
"""

from __future__ import annotations

import base64
import io
import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pongexp import stats
from pongexp.config import FIELDS
from pongexp.tracking import init_store, mlflow_client


def method_label(algorithm: str, memory: str) -> str:
    """A method's name in tables and figures: ``DQN``, ``SARSA+LSTM``, ..."""
    return algorithm.upper() + ("" if memory == "none" else f"+{memory.upper()}")


# every method the config allows (algorithm × memory), in the order of its choices
METHODS = [
    (algorithm, memory)
    for algorithm in FIELDS["algorithm"].metadata["choices"]
    for memory in FIELDS["memory"].metadata["choices"]
]
LABELS = {method: method_label(*method) for method in METHODS}


class ReportError(RuntimeError):
    """The report cannot be made (e.g. no registered models); one line."""


@dataclass
class ModelEntry:
    """One registered model version of the study, with what the report learns about it."""

    method: str
    name: str
    version: str
    run_id: str
    seed: int
    rewards: np.ndarray = field(default_factory=lambda: np.zeros(0))
    eval_seconds: float | None = None  # None: read from the cache


def find_models(client, study: str) -> list[ModelEntry]:
    """Every registered version of the study's models (``model_io.find_study_models``), in
    the order of METHODS, then by seed and version."""
    from pongexp.model_io import find_study_models

    out = [
        ModelEntry(
            LABELS[method],
            version.name,
            version.version,
            version.run_id,
            int(version.tags.get("pongexp.seed", 0)),
        )
        for method, version in find_study_models(client, study, METHODS)
    ]
    order = list(LABELS.values())
    out.sort(key=lambda m: (order.index(m.method), m.seed, int(m.version)))
    return out


def test_rewards(client, m: ModelEntry, games: int, seed: int, uri: str, replay: bool) -> None:
    """Fill ``m.rewards``: from the run's cached artifact, else by playing ``games`` games."""
    from pongexp.evaluate import evaluate_model

    art = f"eval/test_rewards-G{games}-S{seed}.json"
    if not replay:
        with tempfile.TemporaryDirectory() as tmp:
            try:
                path = client.download_artifacts(m.run_id, art, tmp)
                m.rewards = np.array(json.loads(Path(path).read_text())["rewards"])
                return
            except Exception:  # noqa: BLE001 - not cached yet
                pass
    t0 = time.perf_counter()
    rewards, _, _ = evaluate_model(f"models:/{m.name}/{m.version}", games, seed, uri)
    m.eval_seconds = time.perf_counter() - t0
    m.rewards = rewards
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / Path(art).name
        p.write_text(
            json.dumps(
                {
                    "games": games,
                    "seed": seed,
                    "model": f"{m.name}/{m.version}",
                    "rewards": rewards.tolist(),
                }
            )
        )
        client.log_artifact(m.run_id, str(p), "eval")


def training_table(client, models: list[ModelEntry]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Table 1: steps, episodes and wall time per run, and their mean per method."""
    rows = []
    for m in models:
        met = client.get_run(m.run_id).data.metrics
        rows.append(
            {
                "method": m.method,
                "seed": m.seed,
                "version": m.version,
                "steps": int(met.get("total_steps", 0)),
                "episodes": int(met.get("total_episodes", 0)),
                "wall_hours": met.get("wall_seconds", 0.0) / 3600,
            }
        )
    per_run = pd.DataFrame(rows)
    mean = per_run.groupby("method", sort=False)[["steps", "episodes", "wall_hours"]].mean()
    mean.insert(0, "seeds", per_run.groupby("method", sort=False).size())
    return per_run, mean.reset_index()


def training_curves(client, models: list[ModelEntry]) -> dict[str, list[np.ndarray]]:
    """Per method, the episode rewards of each seed's run in episode order."""
    out: dict[str, list[np.ndarray]] = {}
    for m in models:
        hist = sorted(client.get_metric_history(m.run_id, "episode_reward"), key=lambda x: x.step)
        out.setdefault(m.method, []).append(np.array([h.value for h in hist]))
    return out


def _fig_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def plot_training(curves: dict[str, list[np.ndarray]], alpha: float) -> bytes:
    """Table 2: EWMA of training reward against episode, mean over seeds with a min-max band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for method, runs in curves.items():
        runs = [r for r in runs if len(r)]
        if not runs:
            continue
        n = min(len(r) for r in runs)
        sm = np.stack([stats.ewma(r[:n], alpha) for r in runs])
        x = np.arange(n)
        (line,) = ax.plot(x, sm.mean(0), label=f"{method} ({len(runs)} seed(s))")
        if len(runs) > 1:
            ax.fill_between(x, sm.min(0), sm.max(0), color=line.get_color(), alpha=0.2)
    ax.set_xlabel("episode")
    ax.set_ylabel(f"training reward, EWMA (alpha={alpha})")
    ax.set_ylim(-21.5, 21.5)
    ax.grid(alpha=0.3)
    ax.legend()
    png = _fig_png(fig)
    plt.close(fig)
    return png


def plot_histograms(samples: dict[str, np.ndarray]) -> bytes:
    """Table 3: histograms of test rewards per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(1, len(samples))
    cols = 2 if n > 1 else 1
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.2 * rows), squeeze=False)
    bins = np.arange(-21.5, 22.5, 1.0)
    for ax, (method, r) in zip(axes.flat, samples.items(), strict=False):
        ax.hist(r, bins=bins, color="tab:blue", edgecolor="white")
        ax.set_title(f"{method}: mean {r.mean():+.2f} (n={len(r)})")
        ax.set_xlabel("test reward (agent - opponent points)")
        ax.set_ylabel("games")
    for ax in list(axes.flat)[len(samples) :]:
        ax.axis("off")
    fig.tight_layout()
    png = _fig_png(fig)
    plt.close(fig)
    return png


def confidence_table(models: list[ModelEntry], n_resamples: int = 2000) -> pd.DataFrame:
    """Mean and IQM of test rewards per method with stratified (by seed) bootstrap 95% CIs."""
    rows = []
    for method in dict.fromkeys(m.method for m in models):
        groups = [m.rewards for m in models if m.method == method]
        row = {"method": method, "seeds": len(groups), "games": int(sum(map(len, groups)))}
        for st in ("mean", "iqm"):
            point, lo, hi = stats.stratified_bootstrap_ci(groups, st, n_resamples=n_resamples)
            row |= {st: point, f"{st}_ci_low": lo, f"{st}_ci_high": hi}
        rows.append(row)
    return pd.DataFrame(rows)


def improvement_matrix(samples: dict[str, np.ndarray]) -> pd.DataFrame:
    """P(row method's test reward > column method's) + half the ties."""
    names = list(samples)
    mat = [
        [
            stats.probability_of_improvement(samples[a], samples[b]) if a != b else np.nan
            for b in names
        ]
        for a in names
    ]
    return pd.DataFrame(mat, index=names, columns=names)


@dataclass
class Report:
    """Everything a report holds, before it is written out."""

    study: str
    games: int
    models: list[ModelEntry]
    table1: pd.DataFrame
    table1_mean: pd.DataFrame
    table4: pd.DataFrame
    ci: pd.DataFrame
    poi: pd.DataFrame
    per_seed: pd.DataFrame
    notes: list[str]
    figures: dict[str, bytes]
    gifs: dict[str, bytes]


def build(
    study: str,
    games: int = 100,
    tracking_uri: str | None = None,
    seed: int = 0,
    ewma_alpha: float = 0.1,
    replay: bool = False,
    gifs: bool = True,
    progress=print,
) -> Report:
    """Gather models, play (or reuse) test games and compute every table and figure."""
    uri = init_store(tracking_uri)
    client = mlflow_client(uri)
    models = find_models(client, study)
    if not models:
        raise ReportError(f"no registered models are tagged with study {study!r}")
    for i, m in enumerate(models, 1):
        test_rewards(client, m, games, seed, uri, replay)
        how = "cached" if m.eval_seconds is None else f"played in {m.eval_seconds:.1f} s"
        progress(
            f"[{i}/{len(models)}] {m.method} seed {m.seed} (v{m.version}): "
            f"{len(m.rewards)} games {how}, mean {m.rewards.mean():+.2f}"
        )
    samples = {
        meth: np.concatenate([m.rewards for m in models if m.method == meth])
        for meth in dict.fromkeys(m.method for m in models)
    }
    notes = []
    if len(samples) < 2:
        notes.append(f"Only {len(samples)} method has models: the pairwise tests are skipped.")
    table4 = stats.pairwise_tests(samples)
    seeds = {
        meth: np.array([m.rewards.mean() for m in models if m.method == meth]) for meth in samples
    }
    fewest = min(len(v) for v in seeds.values())
    per_seed = stats.per_seed_tests(seeds) if fewest >= 5 else stats.pairwise_tests({})
    if fewest < 5:
        notes.append(
            f"Tests on per-seed means need >= 5 seeds per method (fewest: {fewest}); skipped."
        )
    t1, t1m = training_table(client, models)
    figures = {
        "fig_training.png": plot_training(training_curves(client, models), ewma_alpha),
        "fig_test_hist.png": plot_histograms(samples),
    }
    movies = {}
    if gifs:
        from pongexp.evaluate import evaluate_model, save_gif

        for meth in samples:
            m = next(x for x in models if x.method == meth)
            _, frames, _ = evaluate_model(
                f"models:/{m.name}/{m.version}", 1, seed, uri, record=True
            )
            with tempfile.TemporaryDirectory() as tmp:
                p = Path(tmp) / "g.gif"
                save_gif(frames, str(p))
                movies[f"game_{meth.replace('+', '_').lower()}.gif"] = p.read_bytes()
    return Report(
        study,
        games,
        models,
        t1,
        t1m,
        table4,
        confidence_table(models),
        improvement_matrix(samples),
        per_seed,
        notes,
        figures,
        movies,
    )


def _md(df: pd.DataFrame) -> str:
    if df.empty:
        return "_(none)_"
    cols = list(df.columns)
    lines = ["| " + " | ".join(map(str, cols)) + " |", "|" + "---|" * len(cols)]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(_fmt(v) for v in row) + " |")
    return "\n".join(lines)


def _fmt(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        if np.isnan(v):
            return ""
        if float(v).is_integer() and abs(v) >= 1:  # counts (episodes, seeds, steps)
            return f"{v:,.0f}"
        if abs(v) >= 100:
            return f"{v:,.0f}"
        return f"{v:.3g}" if abs(v) < 1e-2 and v != 0 else f"{v:.3f}"
    return str(v)


def _html_formatters(df: pd.DataFrame) -> dict:
    """Format every float column of ``df`` the way the terminal tables do."""
    return {c: _fmt for c in df.columns if pd.api.types.is_float_dtype(df[c])}


def _sections(r: Report) -> list[tuple[str, str, pd.DataFrame | None, str | None]]:
    """(title, text, table, figure name) in report order."""
    t4 = r.table4
    return [
        ("Table 1: training steps and time", "Per run, from the MLflow runs.", r.table1, None),
        ("Table 1 (mean over seeds)", "", r.table1_mean, None),
        (
            "Table 2: training reward (EWMA)",
            "Mean over seeds; the band spans the seeds.",
            None,
            "fig_training.png",
        ),
        (
            "Table 3: test rewards",
            f"{r.games} greedy test games per model.",
            None,
            "fig_test_hist.png",
        ),
        (
            "Table 4: one-sided Mann-Whitney U tests",
            "Direction by sample mean (the paper's rule); test games pooled over seeds. Reject at "
            f"Bonferroni {0.05 / max(len(t4), 1):.4f} and with Holm's step-down.",
            t4,
            None,
        ),
        (
            "Mean and IQM with 95% stratified bootstrap CIs",
            "Resampling games within each seed's model (scipy.stats.bootstrap, percentile).",
            r.ci,
            None,
        ),
        (
            "Probability of improvement",
            "P(row > column) + 0.5 P(tie) over test games.",
            r.poi.reset_index(names="method"),
            None,
        ),
        (
            "Tests on per-seed means",
            "One value per seed and method, so the conclusion does "
            "not rest on one model per method.",
            r.per_seed,
            None,
        ),
    ]


def check_out(out: Path) -> None:
    """Raise a one-line ReportError unless the report can be written into ``out`` (checked
    before any game is played)."""
    import os

    if out.exists() and not out.is_dir():
        raise ReportError(f"output folder {str(out)!r} is a file")
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK):
        raise ReportError(f"output folder {str(out)!r} cannot be created in {str(probe)!r}")


def write(r: Report, out: Path) -> list[Path]:
    """Write report.md, report.html (self-contained), CSVs, PNGs and GIFs into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, df in (
        ("table1.csv", r.table1),
        ("table1_mean.csv", r.table1_mean),
        ("table4.csv", r.table4),
        ("ci.csv", r.ci),
        ("per_seed_tests.csv", r.per_seed),
    ):
        df.to_csv(out / name, index=False)
        files.append(out / name)
    r.poi.to_csv(out / "prob_improvement.csv")
    rewards = pd.DataFrame(
        [
            {"method": m.method, "seed": m.seed, "version": m.version, "game": i, "reward": v}
            for m in r.models
            for i, v in enumerate(m.rewards)
        ]
    )
    rewards.to_csv(out / "test_rewards.csv", index=False)
    files += [out / "prob_improvement.csv", out / "test_rewards.csv"]
    for name, data in {**r.figures, **r.gifs}.items():
        (out / name).write_bytes(data)
        files.append(out / name)
    md = [f"# Report: study `{r.study}`", ""] + [f"> {n}" for n in r.notes]
    html = [f"<h1>Report: study <code>{r.study}</code></h1>"]
    html += [f"<p class='note'>{n}</p>" for n in r.notes]
    for title, text, df, fig in _sections(r):
        md += ["", f"## {title}", "", text]
        html += [f"<h2>{title}</h2>", f"<p>{text}</p>"]
        if df is not None and df.empty:
            md += ["", "_(none: see the note at the top)_"]
            html.append("<p><em>(none: see the note at the top)</em></p>")
        elif df is not None:
            md += ["", _md(df)]
            html.append(
                "<div class='wide'>"
                + df.to_html(index=False, formatters=_html_formatters(df), na_rep="", border=0)
                + "</div>"
            )
        if fig:
            md += ["", f"![{title}]({fig})"]
            html.append(
                f"<img alt='{title}' src='data:image/png;base64,"
                f"{base64.b64encode(r.figures[fig]).decode()}'>"
            )
    if r.gifs:
        md += ["", "## One test game per method", ""]
        html.append("<h2>One test game per method</h2><div class='gifs'>")
        for name, data in r.gifs.items():
            md.append(f"![{name}]({name})")
            html.append(
                f"<figure><img src='data:image/gif;base64,{base64.b64encode(data).decode()}'>"
                f"<figcaption>{name}</figcaption></figure>"
            )
        html.append("</div>")
    (out / "report.md").write_text("\n".join(md) + "\n")
    style = (
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:1em 0}td,th{padding:4px 10px;"
        "border-bottom:1px solid #ddd;text-align:right}th{background:#f3f3f3}"
        "img{max-width:100%}.note{background:#fff6d5;padding:.5em}"
        ".wide{overflow-x:auto}.wide table{font-size:90%}"
        ".gifs{display:flex;gap:1em;flex-wrap:wrap}"
    )
    (out / "report.html").write_text(
        f"<!doctype html><html><head><meta charset='utf-8'><title>pongexp report {r.study}"
        f"</title><style>{style}</style></head><body>{''.join(html)}</body></html>"
    )
    return [out / "report.md", out / "report.html", *files]


def log_report_run(r: Report, out: Path, tracking_uri: str | None) -> str:
    """A run named ``report`` in the study's experiment, holding every file as an artifact."""
    from pongexp.tracking import experiment_id

    uri = init_store(tracking_uri)
    client = mlflow_client(uri)
    run = client.create_run(
        experiment_id(client, r.study, uri),
        run_name="report",
        tags={"pongexp.study": r.study, "pongexp.report": "true"},
    )
    client.log_param(run.info.run_id, "games", r.games)
    client.log_artifacts(run.info.run_id, str(out))
    client.set_terminated(run.info.run_id)
    return run.info.run_id


def print_tables(r: Report) -> None:
    """The main tables as rich tables in the terminal."""
    from rich.console import Console
    from rich.table import Table

    con = Console()
    # the terminal gets the columns that decide; the CSVs and report.html hold all of them
    short = {
        "Table 4: one-sided Mann-Whitney U (all columns: table4.csv)": (
            r.table4,
            [
                "better",
                "worse",
                "mean_a",
                "mean_b",
                "p",
                "reject_bonferroni",
                "reject_holm",
                "prob_improvement",
            ],
        ),
        "Mean / IQM with 95% bootstrap CIs": (r.ci, None),
        "Table 1 (mean over seeds)": (r.table1_mean, None),
    }
    for title, (df, cols) in short.items():
        if df.empty:
            continue
        if cols:
            df = df[[c for c in cols if c in df.columns]]
        t = Table(title=title)
        for col in df.columns:
            t.add_column(str(col), overflow="fold")
        for _, row in df.iterrows():
            t.add_row(*(_fmt(v) for v in row))
        con.print(t)
    for n in r.notes:
        con.print(f"[yellow]{n}[/yellow]")
