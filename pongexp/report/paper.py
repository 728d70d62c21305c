"""The paper's published figures (its Table 1, test means and Table 4) and a study's beside
them: the same methods' steps, hours and test rewards, and the paper's six tests run again on
the study's test games, in the paper's direction."""

from __future__ import annotations

import numpy as np
import pandas as pd

from pongexp import stats

# method: (agent steps, hours on one GTX 1650 Ti, mean of 100 test games), one seed each
PAPER_RUNS = {
    "DQN": (552_879, 4 + 57 / 60, -18.18),
    "DQN+LSTM": (640_492, 6 + 52 / 60, -16.76),
    "SARSA": (558_116, 5 + 13 / 60, -17.29),
    "SARSA+LSTM": (573_230, 6 + 8 / 60, -15.17),
}

# the paper's Table 4: alternative "method 1 is stochastically less than method 2", its p-value
# and whether it rejected (at its Bonferroni threshold, 0.05 / 6)
PAPER_TESTS = [
    ("DQN", "DQN+LSTM", 1.0468054810226425e-08, True),
    ("DQN", "SARSA", 2.9320817666609172e-05, True),
    ("DQN", "SARSA+LSTM", 7.244713698178875e-17, True),
    ("SARSA", "DQN+LSTM", 0.026740222364035584, False),
    ("SARSA", "SARSA+LSTM", 8.154030547674599e-10, True),
    ("DQN+LSTM", "SARSA+LSTM", 2.3414024821110084e-06, True),
]


def beside_the_paper(ci: pd.DataFrame, table1_mean: pd.DataFrame) -> pd.DataFrame:
    """Per method the paper ran: its test mean, steps and hours beside the study's (pooled test
    games with their CIs over games and over seeds; steps, wall hours and hours at the median
    rate as means over seeds)."""
    train = table1_mean.set_index("method")
    rows = []
    for row in ci.itertuples():
        if row.method not in PAPER_RUNS:
            continue
        steps, hours, mean = PAPER_RUNS[row.method]
        rows.append(
            {
                "method": row.method,
                "paper_mean": mean,
                "mean": row.mean,
                "mean_ci_low": row.mean_ci_low,
                "mean_ci_high": row.mean_ci_high,
                "mean_seed_ci_low": row.mean_seed_ci_low,
                "mean_seed_ci_high": row.mean_seed_ci_high,
                "iqm": row.iqm,
                "iqm_ci_low": row.iqm_ci_low,
                "iqm_ci_high": row.iqm_ci_high,
                "iqm_seed_ci_low": row.iqm_seed_ci_low,
                "iqm_seed_ci_high": row.iqm_seed_ci_high,
                "paper_steps": steps,
                "steps": train.loc[row.method, "steps"],
                "paper_hours": hours,
                "wall_hours": train.loc[row.method, "wall_hours"],
                "hours_at_median_rate": train.loc[row.method, "hours_at_median_rate"],
            }
        )
    return pd.DataFrame(rows)


def paper_tests(
    samples: dict[str, np.ndarray], seeds: dict[str, np.ndarray], alpha: float = 0.05
) -> pd.DataFrame:
    """The paper's Table 4 rows whose two methods the study has, each tested again in the
    paper's direction (method 1 stochastically less than method 2) on the study's pooled test
    games and, where both methods have ``stats.MIN_SEEDS`` seeds or more, on the seeds' mean
    rewards (``seed_p``; NaN with fewer), each rejected at Bonferroni ``alpha`` over the rows
    tested; with the probability that method 2 beats method 1 over games and over seeds."""
    rows = [t for t in PAPER_TESTS if t[0] in samples and t[1] in samples]
    threshold = alpha / max(len(rows), 1)
    out = []
    for one, two, paper_p, paper_reject in rows:
        p = stats.mann_whitney_less(samples[one], samples[two])
        enough = min(len(seeds[one]), len(seeds[two])) >= stats.MIN_SEEDS
        seed_p = stats.mann_whitney_less(seeds[one], seeds[two]) if enough else float("nan")
        out.append(
            {
                "method_1": one,
                "method_2": two,
                "paper_p": paper_p,
                "paper_reject": paper_reject,
                "mean_1": float(np.mean(samples[one])),
                "mean_2": float(np.mean(samples[two])),
                "p": p,
                "reject": p < threshold,
                "same_verdict": (p < threshold) == paper_reject,
                "seed_p": seed_p,
                "seed_reject": seed_p < threshold if enough else None,
                "prob_improvement": stats.probability_of_improvement(samples[two], samples[one]),
                "seed_prob_improvement": stats.probability_of_improvement(seeds[two], seeds[one]),
            }
        )
    columns = [
        "method_1",
        "method_2",
        "paper_p",
        "paper_reject",
        "mean_1",
        "mean_2",
        "p",
        "reject",
        "same_verdict",
        "seed_p",
        "seed_reject",
        "prob_improvement",
        "seed_prob_improvement",
    ]
    return pd.DataFrame(out, columns=columns)


def claims_table(tests: pd.DataFrame, seeds: dict[str, np.ndarray]) -> pd.DataFrame:
    """The paper's claims at a glance, one row per ``paper_tests`` row: the claim (method 1
    scores less than method 2), its p in the paper, on the pooled test games and on the seeds'
    mean rewards, each with its verdict, and the seed pairs in the claim's favour (pairs of one
    seed of each method in which method 2's model scored more, ties half). Cells are text; the
    figures are in paper_tests.csv."""

    def p_text(p: float, rejected: object) -> str:
        if pd.isna(p):
            return ""
        num = f"{p:.1e}" if p < 0.001 else f"{p:.3f}"
        return f"{num} ({'rejected' if rejected else 'not rejected'})"

    rows = []
    for t in tests.itertuples():
        pairs = len(seeds[t.method_1]) * len(seeds[t.method_2])
        favour = round(t.seed_prob_improvement * pairs * 2) / 2  # ties count half
        rows.append(
            {
                "the paper's claim": f"{t.method_1} < {t.method_2}",
                "paper: p": p_text(t.paper_p, t.paper_reject),
                "pooled games: p": p_text(t.p, t.reject),
                "seeds' means: p": p_text(t.seed_p, t.seed_reject),
                "seed pairs for the claim": f"{favour:g} of {pairs}",
            }
        )
    columns = [
        "the paper's claim",
        "paper: p",
        "pooled games: p",
        "seeds' means: p",
        "seed pairs for the claim",
    ]
    return pd.DataFrame(rows, columns=columns)
