"""The report's tables from its models: Table 1 (training), the runs' curves behind Table 2
and the per-run figure, bootstrap CIs per method and per model, how smoothly each method
plays, the probability of improvement, and the findings at a glance."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from pongexp import stats
from pongexp.report.models import ModelEntry, ReportError


def _finite(m: ModelEntry, key: str, values: list[float], *, counts: bool) -> np.ndarray:
    """``values`` of the metric ``key`` of ``m``'s run, all finite, and not negative where they
    ``counts`` (steps, episodes, seconds, rates); a one-line ReportError otherwise: any writer
    of the store can log any number."""
    a = np.asarray(values, dtype=float)
    bad = ~np.isfinite(a) | ((a < 0) if counts else False)
    if bad.any():
        raise ReportError(
            f"{m.method} seed {m.seed} (run {m.run_id}): metric {key} holds {float(a[bad][0])!r}, "
            f"not a {'count' if counts else 'finite number'}"
        )
    return a


def training_table(client, models: list[ModelEntry]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Table 1: steps, episodes and wall time per run, the median of its logged steps per
    second (which, unlike the wall time, a pause of the run hardly moves) and the hours its steps
    take at that rate, how it computed (torch threads, precision, CPU: what its hours depend
    on), and their mean per method."""
    rows = []
    for m in models:
        met, tags = m.run_data.metrics, m.run_data.tags
        history = client.get_metric_history(m.run_id, "steps_per_second")
        rates = _finite(m, "steps_per_second", [h.value for h in history], counts=True)
        rate = float(np.median(rates)) if len(rates) else float("nan")
        steps, episodes, wall = (
            float(_finite(m, key, [met.get(key, 0.0)], counts=True)[0])
            for key in ("total_steps", "total_episodes", "wall_seconds")
        )
        rows.append(
            {
                "method": m.method,
                "seed": m.seed,
                "version": m.version,
                "steps": int(steps),
                "episodes": int(episodes),
                "wall_hours": wall / 3600,
                "steps_per_s": rate,
                "hours_at_median_rate": steps / rate / 3600 if rate > 0 else float("nan"),
                "threads": tags.get("pongexp.torch_threads", ""),
                "precision": tags.get("pongexp.precision", ""),
                "cpu": tags.get("pongexp.cpu", ""),
            }
        )
    per_run = pd.DataFrame(rows)
    cols = ["steps", "episodes", "wall_hours", "steps_per_s", "hours_at_median_rate"]
    mean = per_run.groupby("method", sort=False)[cols].mean()
    mean.insert(0, "seeds", per_run.groupby("method", sort=False).size())
    return per_run, mean.reset_index()


@dataclass(frozen=True, kw_only=True)
class RunCurve:
    """One model's training run: each episode's reward and the agent steps at its end, and
    the evaluations during training (mean of the greedy games) at their agent steps."""

    seed: int
    steps: np.ndarray
    rewards: np.ndarray
    eval_steps: np.ndarray
    eval_means: np.ndarray


def run_curves(client, models: list[ModelEntry]) -> dict[str, list[RunCurve]]:
    """Per method, the curves of each seed's run (episodes in order)."""

    def history(m: ModelEntry, key: str, counts: bool) -> tuple[np.ndarray, np.ndarray]:
        hist = sorted(client.get_metric_history(m.run_id, key), key=lambda x: x.step)
        values = _finite(m, key, [h.value for h in hist], counts=counts)
        return np.array([h.step for h in hist]), values

    out: dict[str, list[RunCurve]] = {}
    for m in models:
        _, rewards = history(m, "episode_reward", counts=False)
        _, steps = history(m, "episode_steps", counts=True)  # cumulative agent steps, per episode
        eval_steps, eval_means = history(m, "eval_reward_mean", counts=False)
        curve = RunCurve(
            seed=m.seed, steps=steps, rewards=rewards, eval_steps=eval_steps, eval_means=eval_means
        )
        out.setdefault(m.method, []).append(curve)
    return out


def confidence_table(models: list[ModelEntry], *, n_resamples: int = 2000) -> pd.DataFrame:
    """Mean and IQM of test rewards per method with two bootstrap 95% CIs: ``ci`` resamples the
    games within each seed's model (these trained models), ``seed_ci`` the seeds and then their
    games (another set of seeds; empty with one seed)."""
    rows = []
    for method in dict.fromkeys(m.method for m in models):
        groups = [m.rewards for m in models if m.method == method]
        row = {"method": method, "seeds": len(groups), "games": int(sum(map(len, groups)))}
        for st in ("mean", "iqm"):
            point, lo, hi = stats.stratified_bootstrap_ci(groups, st, n_resamples=n_resamples)
            _, seed_lo, seed_hi = stats.seed_bootstrap_ci(groups, st, n_resamples=n_resamples)
            row |= {st: point, f"{st}_ci_low": lo, f"{st}_ci_high": hi}
            row |= {f"{st}_seed_ci_low": seed_lo, f"{st}_seed_ci_high": seed_hi}
        rows.append(row)
    return pd.DataFrame(rows)


def model_table(models: list[ModelEntry], *, n_resamples: int = 2000) -> pd.DataFrame:
    """Each model's test games, one row per method and seed: the mean with a percentile
    bootstrap 95% CI over its games, the IQM, the lowest and the highest game."""
    rows = []
    for m in models:
        point, lo, hi = stats.stratified_bootstrap_ci([m.rewards], "mean", n_resamples=n_resamples)
        rows.append(
            {
                "method": m.method,
                "seed": m.seed,
                "version": m.version,
                "games": len(m.rewards),
                "mean": point,
                "mean_ci_low": lo,
                "mean_ci_high": hi,
                "iqm": stats.iqm(m.rewards),
                "min": float(m.rewards.min()),
                "max": float(m.rewards.max()),
            }
        )
    return pd.DataFrame(rows)


def method_samples(
    models: list[ModelEntry],
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per method in the models' order: its test games pooled over seeds, and each seed's
    mean reward."""
    samples = {
        meth: np.concatenate([m.rewards for m in models if m.method == meth])
        for meth in dict.fromkeys(m.method for m in models)
    }
    seeds = {
        meth: np.array([m.rewards.mean() for m in models if m.method == meth]) for meth in samples
    }
    return samples, seeds


def glance_table(
    ci: pd.DataFrame, per_model: pd.DataFrame, paper_means: dict[str, float]
) -> pd.DataFrame:
    """One row per method that a reader takes in at a glance: the paper's test mean (where
    ``paper_means`` has the method), the mean and IQM of the pooled test games each with its
    95% CI over seeds (``confidence_table``'s seed_ci; none with one seed), and each seed's
    model's mean, in seed order. Cells are text, signed to 2 decimals: the figures themselves
    are in ci.csv and per_model.csv."""

    def signed(v: float) -> str:
        return f"{v:+.2f}"

    def with_ci(row, st: str) -> str:
        lo, hi = getattr(row, f"{st}_seed_ci_low"), getattr(row, f"{st}_seed_ci_high")
        point = signed(getattr(row, st))
        return point if np.isnan(lo) else f"{point} [{signed(lo)}, {signed(hi)}]"

    rows = []
    for row in ci.itertuples():
        seeds = per_model[per_model.method == row.method].sort_values("seed")
        out = {"method": row.method}
        if paper_means:
            paper = paper_means.get(row.method)
            out["paper: mean (1 seed)"] = "" if paper is None else signed(paper)
        out["mean [95% CI over seeds]"] = with_ci(row, "mean")
        out["IQM [95% CI over seeds]"] = with_ci(row, "iqm")
        out["each seed's model"] = ", ".join(map(signed, seeds["mean"]))
        rows.append(out)
    return pd.DataFrame(rows)


# ALE's minimal action set for Pong, in the order of the network's outputs
PONG_ACTIONS = ("NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE")


def _action_names(n: int) -> list[str]:
    return list(PONG_ACTIONS) if n == len(PONG_ACTIONS) else [f"action {i}" for i in range(n)]


def action_table(models: list[ModelEntry]) -> pd.DataFrame:
    """How smoothly each method plays its test games: action changes per step (mean over
    games, and the range of the per-seed means) and the share of each action."""
    rows = []
    for method in dict.fromkeys(m.method for m in models):
        runs = [m.actions for m in models if m.method == method and len(m.actions.steps)]
        if not runs:
            continue
        rate = np.concatenate([a.change_rate for a in runs])
        per_seed = [a.change_rate.mean() for a in runs]
        counts = sum(a.counts.sum(0) for a in runs)
        row = {
            "method": method,
            "changes_per_step": rate.mean(),
            "seed_min": min(per_seed),
            "seed_max": max(per_seed),
            "steps_per_game": np.concatenate([a.steps for a in runs]).mean(),
        }
        row |= dict(zip(_action_names(len(counts)), counts / max(counts.sum(), 1), strict=True))
        rows.append(row)
    return pd.DataFrame(rows)


def improvement_matrix(samples: dict[str, np.ndarray]) -> pd.DataFrame:
    """P(row method's value > column method's) + half the ties: over test games, or over the
    seeds' mean test rewards."""
    names = list(samples)
    mat = [
        [
            stats.probability_of_improvement(samples[a], samples[b]) if a != b else np.nan
            for b in names
        ]
        for a in names
    ]
    return pd.DataFrame(mat, index=names, columns=names)
