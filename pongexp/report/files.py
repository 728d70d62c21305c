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
from pongexp.report.sections import Section, sections

GAMES_TEXT = (
    "Test game 0 of each method's lowest seed, in real time: the emulator's screen with the "
    "score (its last frame shows the score before the last point: the game ends on the frame "
    "that scores it) and, beside it, what the agent sees (the newest of its four frames). "
    "Each GIF is kept on the model's training run in MLflow."
)
STYLE = (
    "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
    "table{border-collapse:collapse;margin:1em 0}td,th{padding:4px 10px;"
    "border-bottom:1px solid #ddd;text-align:right}th{background:#f3f3f3}"
    "img{max-width:100%}.note{background:#fff6d5;padding:.5em}"
    ".wide{overflow-x:auto}.wide table{font-size:90%}"
    ".gifs{display:flex;gap:1em;flex-wrap:wrap}"
    "img.game{width:444px;image-rendering:pixelated}"  # 1.5x: two to a row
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
    """A cell: empty for None (a test not run), yes / no, counts of 10,000 and more with
    separators (seeds and versions below that stay as they are), floats to 3 decimals or 3
    significant digits when small."""
    if v is None:
        return ""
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
    files = _write_data(report, out)
    md, html = _pages(report)
    (out / "report.md").write_text("\n".join(md) + "\n")
    (out / "report.html").write_text(
        f"<!doctype html><html><head><meta charset='utf-8'><title>pongexp report {report.study}"
        f"</title><style>{STYLE}</style></head><body>{''.join(html)}</body></html>"
    )
    return [out / "report.md", out / "report.html", *files]


def _write_data(report: Report, out: Path) -> list[Path]:
    """Write the tables as CSVs, the figures and the GIFs into ``out``; the paths written
    (all but seed_prob_improvement.csv)."""
    files = []
    for name, df in (
        ("glance.csv", report.glance),
        ("claims.csv", report.claims),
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
    return files


def _pages(report: Report) -> tuple[list[str], list[str]]:
    """The lines of report.md and the parts of report.html's body: the notes, each section,
    the filmed games."""
    md = [f"# Report: study `{report.study}`", ""] + [f"> {n}" for n in report.notes]
    html = [f"<h1>Report: study <code>{report.study}</code></h1>"]
    html += [f"<p class='note'>{n}</p>" for n in report.notes]
    for section in sections(report):
        section_md, section_html = _section_page(section, report.figures)
        md += section_md
        html += section_html
    if report.gifs:
        md += ["", "## One test game per method", "", GAMES_TEXT, ""]
        html.append(f"<h2>One test game per method</h2><p>{GAMES_TEXT}</p><div class='gifs'>")
        for name, shown in report.gifs.items():
            md += [f"![{shown.method}]({name})", "", f"{shown.caption} ({name})", ""]
            html.append(
                f"<figure><img class='game' alt='{shown.caption}' "
                f"src='data:image/gif;base64,{base64.b64encode(shown.gif).decode()}'>"
                f"<figcaption>{shown.caption}</figcaption></figure>"
            )
        html.append("</div>")
    return md, html


def _section_page(section: Section, figures: dict[str, bytes]) -> tuple[list[str], list[str]]:
    """One section's lines of report.md and parts of report.html: its title, text, table
    (or that it has none) and figure (embedded in the HTML)."""
    title, text, df, fig = section
    md = ["", f"## {title}", "", text]
    html = [f"<h2>{title}</h2>", f"<p>{text}</p>"]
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
            f"{base64.b64encode(figures[fig]).decode()}'>"
        )
    return md, html


def print_tables(report: Report) -> None:
    """The main tables as rich tables in the terminal."""
    from rich.console import Console
    from rich.table import Table

    con = Console()
    for title, (df, cols) in _terminal_tables(report).items():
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


def _terminal_tables(report: Report) -> dict[str, tuple[pd.DataFrame, list[str] | None]]:
    """The tables the terminal shows, by title, each with the columns that decide (None: all
    of them); the CSVs and report.html hold all of them."""
    return {
        "At a glance (glance.csv)": (report.glance, None),
        "The paper's claims (claims.csv)": (report.claims, None),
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
            [
                "method_1",
                "method_2",
                "paper_p",
                "p",
                "paper_reject",
                "reject",
                "same_verdict",
                "seed_p",
                "seed_reject",
            ],
        ),
        "Action changes per step (all columns: actions.csv)": (
            report.actions,
            ["method", "changes_per_step", "seed_min", "seed_max", "steps_per_game"],
        ),
    }
