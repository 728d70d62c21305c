"""The report's figures as PNG bytes: training curves (Table 2), every run's evaluations
and training reward by agent step, test-reward histograms (Table 3), how smoothly each
method plays."""

from __future__ import annotations

import io
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from pongexp import stats
from pongexp.report.tables import PONG_ACTIONS, RunCurve


def png(draw: Callable[[Any, Any], None], **subplots: Any) -> bytes:
    """A new figure ``plt.subplots(**subplots)`` filled by ``draw(fig, axes)``, as PNG bytes;
    on the Agg backend (no display needed), closed afterwards so figures do not pile up."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(**subplots)
    draw(fig, axes)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def plot_training(curves: dict[str, list[RunCurve]], alpha: float) -> bytes:
    """Table 2: EWMA of training reward against episode, mean over seeds with a min-max band."""

    def draw(fig, ax) -> None:
        for method, runs in curves.items():
            rewards = [c.rewards for c in runs if len(c.rewards)]
            if not rewards:
                continue
            n = min(len(r) for r in rewards)
            sm = np.stack([stats.ewma(r[:n], alpha) for r in rewards])
            x = np.arange(n)
            (line,) = ax.plot(x, sm.mean(0), label=f"{method} ({len(rewards)} seed(s))")
            if len(rewards) > 1:
                ax.fill_between(x, sm.min(0), sm.max(0), color=line.get_color(), alpha=0.2)
        ax.set_xlabel("episode")
        ax.set_ylabel(f"training reward, EWMA (alpha={alpha})")
        ax.set_ylim(-21.5, 21.5)
        ax.grid(alpha=0.3)
        ax.legend()

    return png(draw, figsize=(8, 4.5))


def plot_runs(curves: dict[str, list[RunCurve]], alpha: float) -> bytes:
    """Every run by agent step, one panel per method and one colour per seed: the evaluations
    during training (dots) and the EWMA of its training reward (thin line)."""
    cols = 2 if len(curves) > 1 else 1
    rows = max(1, -(-len(curves) // cols))

    from matplotlib.ticker import FuncFormatter

    def draw(fig, axes) -> None:
        flat = axes.ravel()
        for ax, (method, runs) in zip(flat, curves.items(), strict=False):
            for i, c in enumerate(sorted(runs, key=lambda c: c.seed)):
                color = f"C{i}"
                if len(c.rewards):
                    ax.plot(c.steps, stats.ewma(c.rewards, alpha), color=color, lw=0.8, alpha=0.6)
                ax.plot(c.eval_steps, c.eval_means, "o-", color=color, ms=3, label=f"seed {c.seed}")
            ax.set_title(method)
            ax.set_xlabel("agent steps")
            ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k" if x else "0"))
            ax.set_ylabel("reward")
            ax.set_ylim(-21.5, 21.5)
            ax.grid(alpha=0.3)
            ax.legend(loc="upper left", fontsize=8)
        for ax in flat[len(curves) :]:
            ax.set_visible(False)
        fig.suptitle(f"dots: evaluation during training; line: training reward, EWMA ({alpha})")
        fig.tight_layout()

    return png(draw, nrows=rows, ncols=cols, figsize=(6 * cols, 3.6 * rows), squeeze=False)


def plot_histograms(samples: dict[str, np.ndarray]) -> bytes:
    """Table 3: histograms of test rewards per method."""
    n = max(1, len(samples))
    cols = 2 if n > 1 else 1
    rows = (n + cols - 1) // cols

    def draw(fig, axes) -> None:
        bins = np.arange(-21.5, 22.5, 1.0)
        for ax, (method, r) in zip(axes.flat, samples.items(), strict=False):
            ax.hist(r, bins=bins, color="tab:blue", edgecolor="white")
            ax.set_title(f"{method}: mean {r.mean():+.2f} (n={len(r)})")
            ax.set_xlabel("test reward (agent - opponent points)")
            ax.set_ylabel("games")
        for ax in list(axes.flat)[len(samples) :]:
            ax.axis("off")
        fig.tight_layout()

    return png(draw, nrows=rows, ncols=cols, figsize=(5 * cols, 3.2 * rows), squeeze=False)


def plot_actions(table: pd.DataFrame) -> bytes:
    """Action changes per step and the share of each action, per method."""

    def draw(fig, axes) -> None:
        left, right = axes
        x = np.arange(len(table))
        rate = table["changes_per_step"].to_numpy()
        # the pooled mean lies within the seeds' range, up to rounding: clip that to 0 (when
        # seeds play alike, e.g. agents that lose every game the same way, it falls just outside)
        low, high = table["seed_min"].to_numpy(), table["seed_max"].to_numpy()
        err = np.clip([rate - low, high - rate], 0.0, None)
        left.bar(x, rate, yerr=err, capsize=4, color="tab:blue")
        left.set_xticks(x, table["method"])
        left.set_ylabel("action changes per step (bars: seed range)")
        bottom = np.zeros(len(table))
        for name in [c for c in table.columns if c in PONG_ACTIONS or c.startswith("action ")]:
            share = table[name].to_numpy()
            right.bar(x, share, bottom=bottom, label=name)
            bottom += share
        right.set_xticks(x, table["method"])
        right.set_ylabel("share of steps")
        right.legend(fontsize=8, bbox_to_anchor=(1.02, 1), loc="upper left")
        fig.tight_layout()

    return png(draw, nrows=1, ncols=2, figsize=(11, 4))
