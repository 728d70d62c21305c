"""Statistics for the report stage: pure functions on numpy arrays and pandas frames.

The paper's comparison is a one-sided Mann-Whitney U test between each pair of methods, with
the direction chosen by the sample means and a Bonferroni-corrected threshold (0.05 / 6 for four
methods). Holm's step-down correction, effect sizes, smoothing (EWMA), the interquartile mean and
two bootstrap confidence intervals (over the games of given models, and over seeds and games)
complete the set.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
import pandas as pd

# the fewest seeds per method that the report tests on: with 5 against 5 the smallest exact
# one-sided Mann-Whitney p is 1/252 = 0.004, under the Bonferroni threshold 0.05/6 of four
# methods; with 4 it is 1/70 = 0.014, above it
MIN_SEEDS = 5

PAIRWISE_COLUMNS: list[str] = [
    "a",
    "b",
    "better",
    "worse",
    "mean_a",
    "mean_b",
    "u",
    "p",
    "bonferroni_threshold",
    "reject_bonferroni",
    "reject_holm",
    "rank_biserial",
    "prob_improvement",
]


def _sps():
    """scipy.stats, imported on first use: a training process needs none of it, and it would
    cost each one about 2 s at start."""
    from scipy import stats

    return stats


def _as_1d(x: Any, name: str = "x") -> np.ndarray:
    """``x`` flattened to a float array; raise ValueError if it is empty."""
    a = np.asarray(x, dtype=float).ravel()
    if a.size == 0:
        raise ValueError(f"{name} is empty")
    return a


def mann_whitney_one_sided(x: Any, y: Any) -> dict[str, Any]:
    """One-sided Mann-Whitney U test, direction chosen by the sample means (the paper's test).

    If ``mean(x) >= mean(y)`` the alternative is "x is stochastically greater than y", else
    "y is stochastically greater than x". Uses scipy's default method ("auto": exact for small
    samples without ties, else the normal approximation).

    Returns a dict: ``better`` ("x" or "y"), ``u`` (U of the better group, as scipy returns it),
    ``p``, ``rank_biserial`` (``2U/(n1 n2) - 1``) and ``prob_improvement`` (``U/(n1 n2)``,
    i.e. P(better > worse) + 0.5 P(tie)).
    """
    xa, ya = _as_1d(x, "x"), _as_1d(y, "y")
    if xa.mean() >= ya.mean():
        better, hi, lo = "x", xa, ya
    else:
        better, hi, lo = "y", ya, xa
    res = _sps().mannwhitneyu(hi, lo, alternative="greater")
    u = float(res.statistic)
    prob = u / (hi.size * lo.size)
    return {
        "better": better,
        "u": u,
        "p": float(res.pvalue),
        "rank_biserial": 2.0 * prob - 1.0,
        "prob_improvement": prob,
    }


def mann_whitney_less(x: Any, y: Any) -> float:
    """The p-value of the one-sided Mann-Whitney U test whose alternative is fixed: "x is
    stochastically less than y" (scipy's default method, as ``mann_whitney_one_sided``)."""
    xa, ya = _as_1d(x, "x"), _as_1d(y, "y")
    return float(_sps().mannwhitneyu(xa, ya, alternative="less").pvalue)


def bonferroni(pvals: Sequence[float], alpha: float = 0.05) -> tuple[float, list[bool]]:
    """Bonferroni correction: threshold ``alpha / m``; reject where ``p < threshold`` (strict).

    Strict inequality, as the paper compares each p-value against 0.05 / 6. With no p-values the
    threshold is ``alpha`` and nothing is rejected.
    """
    p = np.asarray(pvals, dtype=float).ravel()
    threshold = alpha / p.size if p.size else alpha
    return threshold, [bool(v < threshold) for v in p]


def holm(pvals: Sequence[float], alpha: float = 0.05) -> list[bool]:
    """Holm-Bonferroni step-down correction; rejections in the original order.

    Sort the p-values ascending; reject ``p_(i)`` while ``p_(i) <= alpha / (m - i)`` (i from 0)
    and stop at the first one that fails: it and all larger p-values are kept.
    """
    p = np.asarray(pvals, dtype=float).ravel()
    m = p.size
    reject = [False] * m
    for i, idx in enumerate(np.argsort(p, kind="stable")):
        if not p[idx] <= alpha / (m - i):
            break
        reject[int(idx)] = True
    return reject


def pairwise_tests(samples: Mapping[str, Any], alpha: float = 0.05) -> pd.DataFrame:
    """One-sided Mann-Whitney tests for every unordered pair of methods.

    Pairs follow ``itertools.combinations`` over the mapping's order (4 methods give 6 rows).
    Bonferroni and Holm corrections are over all the pairs in the frame. Columns are
    ``PAIRWISE_COLUMNS``; fewer than two methods give an empty frame with those columns.
    """
    names = list(samples)
    if len(names) < 2:
        return pd.DataFrame({c: pd.Series(dtype=object) for c in PAIRWISE_COLUMNS})
    rows = []
    for a, b in itertools.combinations(names, 2):
        xa, xb = _as_1d(samples[a], a), _as_1d(samples[b], b)
        r = mann_whitney_one_sided(xa, xb)
        better, worse = (a, b) if r["better"] == "x" else (b, a)
        rows.append(
            {
                "a": a,
                "b": b,
                "better": better,
                "worse": worse,
                "mean_a": float(xa.mean()),
                "mean_b": float(xb.mean()),
                "u": r["u"],
                "p": r["p"],
                "rank_biserial": r["rank_biserial"],
                "prob_improvement": r["prob_improvement"],
            }
        )
    pvals = [row["p"] for row in rows]
    threshold, rej_bonf = bonferroni(pvals, alpha)
    rej_holm = holm(pvals, alpha)
    for row, rb, rh in zip(rows, rej_bonf, rej_holm, strict=True):
        row["bonferroni_threshold"] = threshold
        row["reject_bonferroni"] = rb
        row["reject_holm"] = rh
    return pd.DataFrame(rows, columns=PAIRWISE_COLUMNS)


def ewma(x: Any, alpha: float, adjust: bool = False) -> np.ndarray:
    """Exponentially weighted moving average, equal to pandas' ``ewm(alpha=alpha).mean()``.

    ``adjust=False``: ``y_0 = x_0``, ``y_t = (1 - alpha) y_{t-1} + alpha x_t``.
    ``adjust=True`` (pandas' default): ``y_t = sum_i w_i x_{t-i} / sum_i w_i`` with
    ``w_i = (1 - alpha)^i``. ``alpha`` must be in (0, 1]; ``x`` must be finite (no NaN handling).
    """
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha must be in (0, 1], got {alpha}")
    xa = np.asarray(x, dtype=float).ravel()
    if not np.all(np.isfinite(xa)):
        raise ValueError("x must be finite")
    out = np.empty_like(xa)
    if xa.size == 0:
        return out
    decay = 1.0 - alpha
    if adjust:
        num = den = 0.0
        for t, v in enumerate(xa):
            num = v + decay * num
            den = 1.0 + decay * den
            out[t] = num / den
    else:
        y = xa[0]
        for t, v in enumerate(xa):
            y = decay * y + alpha * v
            out[t] = y
    return out


def smoothed(x: Sequence[float], alpha: float = 0.1) -> float:
    """The last value of ``ewma(x, alpha)``: the smoothed reward shown while training; NaN
    when ``x`` is empty."""
    return float(ewma(x, alpha)[-1]) if len(x) else float("nan")


def recent_mean(x: Sequence[float], k: int) -> float:
    """The mean of the last ``k`` values of ``x``; NaN when ``x`` is empty."""
    tail = list(x[-k:])
    return float(sum(tail) / len(tail)) if tail else float("nan")


def iqm(x: Any) -> float:
    """Interquartile mean: the mean of the middle 50% (``trim_mean(x, 0.25)``, flattened)."""
    return float(_trim_mean(_as_1d(x)))


def _trim_mean(a: np.ndarray, axis: int = -1) -> np.ndarray:
    """The mean of the middle half along ``axis``, as ``scipy.stats.trim_mean(a, 0.25, axis)``
    computes it (the same partition, so the same bits) without importing scipy."""
    n = a.shape[axis]
    cut = int(0.25 * n)
    part = np.partition(a, (cut, n - cut - 1), axis=axis)
    return np.mean(np.take(part, np.arange(cut, n - cut), axis=axis), axis=axis)


def _stat_fn(statistic: str):
    """The vectorised statistic along ``axis``: "mean" or "iqm"."""
    if statistic == "mean":
        return lambda a, axis=-1: np.mean(a, axis=axis)
    if statistic == "iqm":
        return _trim_mean
    raise ValueError(f"statistic must be 'mean' or 'iqm', got {statistic!r}")


def _strata(groups: Sequence[Any]) -> list[np.ndarray]:
    """The non-empty groups as flat float arrays; ``ValueError`` if there are none."""
    strata = [np.asarray(g, dtype=float).ravel() for g in groups]
    strata = [g for g in strata if g.size]
    if not strata:
        raise ValueError("no data in groups")
    return strata


def stratified_bootstrap_ci(
    groups: Sequence[Any],
    statistic: Literal["mean", "iqm"] = "mean",
    n_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Stratified percentile-bootstrap CI of ``statistic`` over the pooled strata.

    ``groups`` are the strata (e.g. one array of test-game rewards per seed). Each resample draws
    within every stratum with replacement, keeping its size, and computes the statistic over the
    pooled resample; ``scipy.stats.bootstrap`` given several samples does exactly that.
    The percentile method is used because BCa fails (NaN) on degenerate or near-degenerate data.
    Constant strata (one value, or all values equal) are held fixed, since every resample of
    them is themselves; if all strata are constant (e.g. all values identical) the result is
    ``(point, point, point)``.

    Returns ``(point, low, high)`` where ``point`` is the statistic of the pooled data.
    """
    fn = _stat_fn(statistic)
    strata = _strata(groups)
    pooled = np.concatenate(strata)
    point = float(fn(pooled))
    constant = [bool(np.all(g == g[0])) for g in strata]
    varying = [g for g, c in zip(strata, constant, strict=True) if not c]
    fixed = np.concatenate([g for g, c in zip(strata, constant, strict=True) if c] or [np.empty(0)])
    if not varying:
        return point, point, point

    def pooled_stat(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
        parts = [np.moveaxis(s, axis, -1) for s in samples]
        if fixed.size:
            parts.append(np.broadcast_to(fixed, parts[0].shape[:-1] + fixed.shape))
        return fn(np.concatenate(parts, axis=-1), axis=-1)

    res = _sps().bootstrap(
        tuple(varying),
        pooled_stat,
        n_resamples=n_resamples,
        vectorized=True,
        axis=-1,
        confidence_level=confidence,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    ci = res.confidence_interval
    return point, float(ci.low), float(ci.high)


def seed_bootstrap_ci(
    groups: Sequence[Any],
    statistic: Literal["mean", "iqm"] = "mean",
    n_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Two-stage percentile-bootstrap CI of ``statistic`` over the pooled groups.

    ``groups`` are one array of test-game rewards per seed. Each resample draws as many groups
    as there are, with replacement, then each drawn group's values with replacement, and
    computes the statistic over the pooled draws. Where ``stratified_bootstrap_ci`` holds the
    trained models fixed, this asks what another set of seeds could give, so the spread between
    seeds widens it. With few seeds it is coarse and a little narrow: the variance it gives the
    mean of k seeds is (k - 1) / k of the usual estimate.

    Returns ``(point, low, high)``, ``point`` the statistic of the pooled data; with one group
    the spread between seeds is unknown and ``low`` and ``high`` are NaN.
    """
    fn = _stat_fn(statistic)
    strata = _strata(groups)
    point = float(fn(np.concatenate(strata)))
    k = len(strata)
    if k < 2:
        return point, math.nan, math.nan
    rng = np.random.default_rng(seed)
    picks = rng.integers(k, size=(n_resamples, k))
    if len({g.size for g in strata}) == 1:  # the usual case, as many games per seed: at once
        data, n = np.stack(strata), strata[0].size
        games = rng.integers(n, size=(n_resamples, k, n))
        draws = fn(data[picks[..., None], games].reshape(n_resamples, k * n), axis=-1)
    else:
        draws = np.empty(n_resamples)
        for r, row in enumerate(picks):
            pooled = [strata[j][rng.integers(strata[j].size, size=strata[j].size)] for j in row]
            draws[r] = fn(np.concatenate(pooled))
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(draws, [alpha, 1.0 - alpha])
    return point, float(low), float(high)


def probability_of_improvement(x: Any, y: Any) -> float:
    """P(X > Y) + 0.5 P(X = Y) over all pairs (x_i, y_j), exact, computed from mid-ranks."""
    xa, ya = _as_1d(x, "x"), _as_1d(y, "y")
    ranks = _sps().rankdata(np.concatenate([xa, ya]))
    u = ranks[: xa.size].sum() - xa.size * (xa.size + 1) / 2.0
    return float(u / (xa.size * ya.size))


def per_seed_tests(per_seed_means: Mapping[str, Any], alpha: float = 0.05) -> pd.DataFrame:
    """``pairwise_tests`` on per-seed mean rewards (one value per seed per method).

    Needs ``MIN_SEEDS`` or more seeds per method to be meaningful. Returns an empty frame
    (``PAIRWISE_COLUMNS``) if any method has fewer than 2 values.
    """
    if any(np.asarray(v).size < 2 for v in per_seed_means.values()):
        return pairwise_tests({}, alpha)
    return pairwise_tests(per_seed_means, alpha)
