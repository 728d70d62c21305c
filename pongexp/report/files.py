"""The report's files: report.md, a self-contained report.html, CSVs, PNGs, GIFs; the terminal
tables. ``report.build`` makes the ``Report`` these write."""

from __future__ import annotations

import base64
import contextlib
from pathlib import Path

import numpy as np
import pandas as pd

from pongexp.report.build import Report
from pongexp.report.models import ReportError

GAMES_TEXT = (
    "Test game 0 of each method's lowest seed, in real time: the emulator's screen with the "
    "score (its last frame shows the score before the last point: the game ends on the frame "
    "that scores it) and, beside it, what the agent sees (the newest of its four frames). "
    "Each GIF is kept on the model's training run in MLflow."
)


def markdown_table(df: pd.DataFrame) -> str:
    """``df`` as a Markdown table, numbers as the report formats them."""
    if df.empty:
        return "_(none)_"
    cols = list(df.columns)
    lines = ["| " + " | ".join(map(str, cols)) + " |", "|" + "---|" * len(cols)]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(_fmt(v) for v in row) + " |")
    return "\n".join(lines)


def _fmt(v) -> str:
    """A cell: yes / no, counts of 10,000 and more with separators (seeds and versions below
    that stay as they are), floats to 3 decimals or 3 significant digits when small."""
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return f"{v:,}" if abs(v) >= 10_000 else str(v)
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
    """Format every number and yes / no column of ``df`` the way the Markdown tables do."""
    return {c: _fmt for c in df.columns if pd.api.types.is_numeric_dtype(df[c])}


def _sections(report: Report) -> list[tuple[str, str, pd.DataFrame | None, str | None]]:
    """(title, text, table, figure name) in report order."""
    t4 = report.table4
    return [
        ("Table 1: training steps and time", "Per run, from the MLflow runs.", report.table1, None),
        (
            "Table 1 (mean over seeds)",
            "Per method, the mean of its seeds' runs.",
            report.table1_mean,
            None,
        ),
        (
            "Table 2: training reward (EWMA)",
            "Mean over seeds; the band spans the seeds.",
            None,
            "fig_training.png",
        ),
        (
            "Every run, by agent step",
            "Per method and seed: the evaluations during training (mean of the greedy games) "
            "and the EWMA of the training reward.",
            None,
            "fig_runs.png",
        ),
        (
            "Table 3: test rewards",
            f"{report.games} greedy test games per model.",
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
            "Mean and IQM with 95% bootstrap CIs",
            "ci: resampling the games within each seed's model (scipy.stats.bootstrap, "
            "percentile), how sure the figure is for these trained models. seed_ci: resampling "
            "the seeds, then each drawn seed's games (two-stage, percentile), what another set "
            "of seeds could give; empty with one seed, coarse with few.",
            report.ci,
            None,
        ),
        (
            "Beside the paper: its Table 1 and test means",
            "The paper's figures (one seed per method, 100 test games, hours on one GTX 1650 "
            "Ti) beside the study's: the mean and IQM of the pooled test games with their 95% "
            "CIs over games (ci) and over seeds (seed_ci); agent steps, wall hours and the "
            "hours the steps take at the run's median rate (without pauses), as means over "
            "seeds (where they ran: Table 1).",
            report.paper,
            None,
        ),
        (
            "Beside the paper: its Table 4 again",
            "The paper's one-sided tests (method 1 stochastically less than method 2), each run "
            "again on the study's pooled test games in the paper's direction, rejected at "
            f"Bonferroni {0.05 / max(len(report.paper_tests), 1):.4f}; same_verdict: whether "
            "the study agrees. prob_improvement: P(method 2 > method 1) + 0.5 P(tie) over test "
            "games; seed_prob_improvement: the same over the seeds' mean rewards.",
            report.paper_tests,
            None,
        ),
        (
            "Each model's test games",
            "One row per registered model (method and seed): the mean of its games with a 95% "
            "percentile-bootstrap CI, the IQM, the lowest and the highest game; how far the "
            "seeds of one method lie apart.",
            report.per_model,
            None,
        ),
        (
            "Probability of improvement",
            "P(row > column) + 0.5 P(tie) over test games.",
            report.poi.reset_index(names="method"),
            None,
        ),
        (
            "Probability of improvement between seeds",
            "P(row's seed mean > column's) + 0.5 P(tie) over every pair of one seed of each "
            "method (n × m pairs for n and m seeds); 1 means every seed of the row beat every "
            "seed of the column. What the seeds say when there are too few of them for a test.",
            report.seed_poi.reset_index(names="method"),
            None,
        ),
        (
            "How smoothly the agents play",
            "Action changes per step of the test games (mean over games; the range of the "
            "per-seed means) and the share of each action: the paper's proposed future work.",
            report.actions,
            "fig_actions.png",
        ),
        (
            "Tests on per-seed means",
            "One value per seed and method, so the conclusion does "
            "not rest on one model per method.",
            report.per_seed,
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


def write(report: Report, out: Path) -> list[Path]:
    """Write report.md, report.html (self-contained), CSVs, PNGs and GIFs into ``out``: into
    a staging folder beside it first, moved into ``out`` only once every file is written, so
    a full disk leaves ``out`` as it was (a ReportError, one line)."""
    import os
    import shutil

    made = [p for p in (out, *out.parents) if not p.exists()]  # removed again on failure
    staging = out.parent / f".{out.name}.staging-{os.getpid()}"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        written = _write_files(report, staging)
        out.mkdir(exist_ok=True)
        for path in staging.iterdir():  # renames on one file system: they need no space
            os.replace(path, out / path.name)
    except OSError as e:
        shutil.rmtree(staging, ignore_errors=True)
        for path in made:  # out first, then the folders made above it
            with contextlib.suppress(OSError):
                path.rmdir()  # only if empty
        raise ReportError(
            f"report {str(out)!r} cannot be written: {e.strerror or type(e).__name__}; "
            "the folder is as it was"
        ) from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return [out / path.name for path in written]


def _write_files(report: Report, out: Path) -> list[Path]:
    """Write every file of the report into the folder ``out``; the paths written."""
    files = []
    for name, df in (
        ("table1.csv", report.table1),
        ("table1_mean.csv", report.table1_mean),
        ("table4.csv", report.table4),
        ("ci.csv", report.ci),
        ("per_model.csv", report.per_model),
        ("per_seed_tests.csv", report.per_seed),
        ("paper.csv", report.paper),
        ("paper_tests.csv", report.paper_tests),
        ("actions.csv", report.actions),
    ):
        df.to_csv(out / name, index=False)
        files.append(out / name)
    report.poi.to_csv(out / "prob_improvement.csv")
    report.seed_poi.to_csv(out / "seed_prob_improvement.csv")
    rewards = pd.DataFrame(
        [
            {"method": m.method, "seed": m.seed, "version": m.version, "game": i, "reward": v}
            for m in report.models
            for i, v in enumerate(m.rewards)
        ]
    )
    rewards.to_csv(out / "test_rewards.csv", index=False)
    files += [out / "prob_improvement.csv", out / "test_rewards.csv"]
    gifs = {name: shown.gif for name, shown in report.gifs.items()}
    for name, data in {**report.figures, **gifs}.items():
        (out / name).write_bytes(data)
        files.append(out / name)
    md = [f"# Report: study `{report.study}`", ""] + [f"> {n}" for n in report.notes]
    html = [f"<h1>Report: study <code>{report.study}</code></h1>"]
    html += [f"<p class='note'>{n}</p>" for n in report.notes]
    for title, text, df, fig in _sections(report):
        md += ["", f"## {title}", "", text]
        html += [f"<h2>{title}</h2>", f"<p>{text}</p>"]
        if df is not None and df.empty:
            md += ["", "_(none: see the note at the top)_"]
            html.append("<p><em>(none: see the note at the top)</em></p>")
        elif df is not None:
            md += ["", markdown_table(df)]
            html.append(
                "<div class='wide'>"
                + df.to_html(index=False, formatters=_html_formatters(df), na_rep="", border=0)
                + "</div>"
            )
        if fig:
            md += ["", f"![{title}]({fig})"]
            html.append(
                f"<img alt='{title}' src='data:image/png;base64,"
                f"{base64.b64encode(report.figures[fig]).decode()}'>"
            )
    if report.gifs:
        md += ["", "## One test game per method", "", GAMES_TEXT, ""]
        html.append(f"<h2>One test game per method</h2><p>{GAMES_TEXT}</p><div class='gifs'>")
        for name, shown in report.gifs.items():
            md += [f"![{shown.caption}]({name})", "", f"{shown.caption} ({name})", ""]
            html.append(
                f"<figure><img class='game' alt='{shown.caption}' "
                f"src='data:image/gif;base64,{base64.b64encode(shown.gif).decode()}'>"
                f"<figcaption>{shown.caption}</figcaption></figure>"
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
        "img.game{width:444px;image-rendering:pixelated}"  # 1.5x: two to a row
    )
    (out / "report.html").write_text(
        f"<!doctype html><html><head><meta charset='utf-8'><title>pongexp report {report.study}"
        f"</title><style>{style}</style></head><body>{''.join(html)}</body></html>"
    )
    return [out / "report.md", out / "report.html", *files]


def print_tables(report: Report) -> None:
    """The main tables as rich tables in the terminal."""
    from rich.console import Console
    from rich.table import Table

    con = Console()
    # the terminal gets the columns that decide; the CSVs and report.html hold all of them
    short = {
        "Table 4: one-sided Mann-Whitney U (all columns: table4.csv)": (
            report.table4,
            [
                "a",
                "b",
                "mean_a",
                "mean_b",
                "better",
                "p",
                "reject_bonferroni",
                "reject_holm",
                "prob_improvement",
            ],
        ),
        "Mean / IQM with 95% bootstrap CIs (all columns: ci.csv)": (
            report.ci,
            [
                "method",
                "seeds",
                "mean",
                "mean_ci_low",
                "mean_ci_high",
                "mean_seed_ci_low",
                "mean_seed_ci_high",
                "iqm",
            ],
        ),
        "Table 1 (mean over seeds)": (report.table1_mean, None),
        "Beside the paper (all columns: paper.csv)": (
            report.paper,
            [
                "method",
                "paper_mean",
                "mean",
                "mean_ci_low",
                "mean_ci_high",
                "mean_seed_ci_low",
                "mean_seed_ci_high",
                "paper_hours",
                "hours_at_median_rate",
            ],
        ),
        "The paper's Table 4 again (all columns: paper_tests.csv)": (
            report.paper_tests,
            ["method_1", "method_2", "paper_p", "p", "paper_reject", "reject", "same_verdict"],
        ),
        "Action changes per step (all columns: actions.csv)": (
            report.actions,
            ["method", "changes_per_step", "seed_min", "seed_max", "steps_per_game"],
        ),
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
    for n in report.notes:
        con.print(f"[yellow]{n}[/yellow]")
