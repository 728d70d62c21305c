"""What the report says, section by section: each one's title, text, table and figure, in
report order (``files`` writes them as report.md and report.html)."""

from __future__ import annotations

from typing import NamedTuple

import pandas as pd

from pongexp import stats
from pongexp.report.build import Report


class Section(NamedTuple):
    """One section of report.md and report.html: a title, a text, a table and / or a figure."""

    title: str
    text: str
    table: pd.DataFrame | None = None
    figure: str | None = None


def _bonferroni(tests: pd.DataFrame, alpha: float = 0.05) -> str:
    """The Bonferroni threshold over a table's rows of tests, as the report's texts quote it."""
    return f"{alpha / max(len(tests), 1):.4f}"


def sections(report: Report) -> list[Section]:
    """The sections in report order: at a glance, training, test games, the paper, models and
    seeds."""
    return [
        Section(
            "At a glance",
            "Per method: the paper's test mean (one model) beside the study's mean and IQM of "
            "the pooled test games, each with its 95% CI over seeds (what another set of seeds "
            "could give), and each seed's model's mean, in seed order (figures: ci.csv, "
            "per_model.csv).",
            report.glance,
        ),
        Section(
            "The paper's claims",
            "Each of the paper's six claims (method 1 scores less than method 2), tested "
            "one-sided in its direction and rejected at Bonferroni "
            f"{_bonferroni(report.claims)} (rejected: the claim holds): on the "
            "pooled test games, which hold the trained models fixed, and on the seeds' mean "
            "rewards, which ask whether other training runs would come out the same way (from "
            f"{stats.MIN_SEEDS} seeds per method; five against five cannot go below 1/252). "
            "The seed pairs: in how many pairs of one seed of each method method 2's model "
            "scored more, ties half (figures: paper_tests.csv).",
            report.claims,
        ),
        *_training_sections(report),
        *_test_sections(report),
        *_paper_sections(report),
        *_model_sections(report),
    ]


def _training_sections(report: Report) -> list[Section]:
    """Table 1 per run and per method, Table 2's curves, every run's curves."""
    return [
        Section(
            "Table 1: training steps and time", "Per run, from the MLflow runs.", report.table1
        ),
        Section(
            "Table 1 (mean over seeds)",
            "Per method, the mean of its seeds' runs.",
            report.table1_mean,
        ),
        Section(
            "Table 2: training reward (EWMA)",
            "Mean over seeds; the band spans the seeds.",
            figure="fig_training.png",
        ),
        Section(
            "Every run, by agent step",
            "Per method and seed: the evaluations during training (mean of the greedy games) "
            "and the EWMA of the training reward.",
            figure="fig_runs.png",
        ),
    ]


def _test_sections(report: Report) -> list[Section]:
    """Table 3's test rewards, Table 4's tests, the bootstrap CIs."""
    t4 = report.table4
    return [
        Section(
            "Table 3: test rewards",
            f"{report.games} greedy test games per model.",
            figure="fig_test_hist.png",
        ),
        Section(
            "Table 4: one-sided Mann-Whitney U tests",
            "Direction by sample mean (the paper's rule); test games pooled over seeds. Reject at "
            f"Bonferroni {_bonferroni(t4)} and with Holm's step-down.",
            t4,
        ),
        Section(
            "Mean and IQM with 95% bootstrap CIs",
            "ci: resampling the games within each seed's model (scipy.stats.bootstrap, "
            "percentile), how sure the figure is for these trained models. seed_ci: resampling "
            "the seeds, then each drawn seed's games (two-stage, percentile), what another set "
            "of seeds could give; empty with one seed, coarse with few.",
            report.ci,
        ),
    ]


def _paper_sections(report: Report) -> list[Section]:
    """The paper's Table 1, test means and Table 4 beside the study's."""
    return [
        Section(
            "Beside the paper: its Table 1 and test means",
            "The paper's figures (one seed per method, 100 test games, hours on one GTX 1650 "
            "Ti) beside the study's: the mean and IQM of the pooled test games with their 95% "
            "CIs over games (ci) and over seeds (seed_ci); agent steps, wall hours and the "
            "hours the steps take at the run's median rate (without pauses), as means over "
            "seeds (where they ran: Table 1).",
            report.paper,
        ),
        Section(
            "Beside the paper: its Table 4 again",
            "The paper's one-sided tests (method 1 stochastically less than method 2), each run "
            "again on the study's pooled test games in the paper's direction, rejected at "
            f"Bonferroni {_bonferroni(report.paper_tests)}; same_verdict: whether "
            "the study agrees. seed_p, seed_reject: the same test on the seeds' mean rewards "
            f"(one value per model; empty with fewer than {stats.MIN_SEEDS} seeds per method). "
            "prob_improvement: P(method 2 > method 1) + 0.5 P(tie) over test games; "
            "seed_prob_improvement: the same over the seeds' mean rewards.",
            report.paper_tests,
        ),
    ]


def _model_sections(report: Report) -> list[Section]:
    """Each model's games, the probabilities of improvement, the actions, per-seed tests."""
    return [
        Section(
            "Each model's test games",
            "One row per registered model (method and seed): the mean of its games with a 95% "
            "percentile-bootstrap CI, the IQM, the lowest and the highest game; how far the "
            "seeds of one method lie apart.",
            report.per_model,
        ),
        Section(
            "Probability of improvement",
            "P(row > column) + 0.5 P(tie) over test games.",
            report.poi.reset_index(names="method"),
        ),
        Section(
            "Probability of improvement between seeds",
            "P(row's seed mean > column's) + 0.5 P(tie) over every pair of one seed of each "
            "method (n × m pairs for n and m seeds); 1 means every seed of the row beat every "
            "seed of the column. What the seeds say when there are too few of them for a test.",
            report.seed_poi.reset_index(names="method"),
        ),
        Section(
            "How smoothly the agents play",
            "Action changes per step of the test games (mean over games; the range of the "
            "per-seed means) and the share of each action: the paper's proposed future work.",
            report.actions,
            "fig_actions.png",
        ),
        Section(
            "Tests on per-seed means",
            "One value per seed and method, so the conclusion does "
            "not rest on one model per method.",
            report.per_seed,
        ),
    ]
