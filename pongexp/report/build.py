"""The report: registered models -> test games -> statistics -> tables, figures, files, MLflow.

Models are found through the MLflow Model Registry alone: every version of
``pong-{algorithm}-{memory}`` tagged ``pongexp.study = STUDY``. Test rewards of a version are
kept as ``eval/test_rewards-G{games}-S{seed}.json`` on the version's run, so a second report
does not replay them unless ``replay=True``.
"""

from __future__ import annotations

import io
import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pongexp import stats
from pongexp.agent.play import ActionStats
from pongexp.config import FIELDS
from pongexp.tracking.store import check_writable, init_store, mlflow_client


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
    actions: ActionStats = field(default_factory=lambda: ActionStats())
    eval_seconds: float | None = None  # None: read from the cache


def find_models(client, study: str) -> list[ModelEntry]:
    """Every registered version of the study's models (``registry.find_study_models``), in
    the order of METHODS, then by seed and version."""
    from pongexp.tracking.registry import find_study_models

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


def _read_cached(path: Path) -> tuple[np.ndarray, ActionStats]:
    """Rewards and action statistics of a cached test-games file, an untrusted file from the
    store read with the archive's bound (ReportError if unreadable, KeyError if incomplete)."""
    from pongexp.archive.read import MAX_JSON_BYTES
    from pongexp.tracking.untrusted import read_json

    cached = read_json(path, f"cached test games {path.name}", MAX_JSON_BYTES, ReportError)
    actions = ActionStats(
        np.array(cached["action_steps"], dtype=np.int64),
        np.array(cached["action_changes"], dtype=np.int64),
        np.array(cached["action_counts"], dtype=np.int64),
    )
    return np.array(cached["rewards"]), actions


def test_rewards(client, m: ModelEntry, games: int, seed: int, uri: str, replay: bool) -> None:
    """Fill ``m.rewards`` and ``m.actions``: from the run's cached artifact, else (or when the
    cache predates action statistics) by playing ``games`` games."""
    from pongexp.report.games import evaluate_model

    art = f"eval/test_rewards-G{games}-S{seed}.json"
    if not replay:
        with tempfile.TemporaryDirectory() as tmp:
            try:
                path = client.download_artifacts(m.run_id, art, tmp)
                m.rewards, m.actions = _read_cached(Path(path))
                return
            except Exception:  # noqa: BLE001 - not cached yet
                pass
    t0 = time.perf_counter()
    rewards, _, _ = evaluate_model(
        f"models:/{m.name}/{m.version}", games, seed, uri, actions=m.actions
    )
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
                    "action_steps": m.actions.steps.tolist(),
                    "action_changes": m.actions.changes.tolist(),
                    "action_counts": m.actions.counts.tolist(),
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


def plot_actions(table: pd.DataFrame) -> bytes:
    """Action changes per step and the share of each action, per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    x = np.arange(len(table))
    rate = table["changes_per_step"].to_numpy()
    # the pooled mean lies within the seeds' range, up to rounding: clip that to 0 (when seeds
    # play alike, e.g. agents that lose every game the same way, it falls just outside)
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
    png = _fig_png(fig)
    plt.close(fig)
    return png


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
    actions: pd.DataFrame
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
    check_writable(uri)  # the games' cache and the report's run go there: before any game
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
    actions = action_table(models)
    figures = {
        "fig_training.png": plot_training(training_curves(client, models), ewma_alpha),
        "fig_test_hist.png": plot_histograms(samples),
        "fig_actions.png": plot_actions(actions),
    }
    movies = {}
    if gifs:
        from pongexp.report.games import evaluate_model, save_gif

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
        actions,
        notes,
        figures,
        movies,
    )


def log_report_run(report: Report, out: Path, tracking_uri: str | None) -> str:
    """A run named ``report`` in the study's report experiment (``report_experiment``),
    holding every file as an artifact."""
    from pongexp.tracking.store import experiment_id, report_experiment

    uri = init_store(tracking_uri)
    client = mlflow_client(uri)
    run = client.create_run(
        experiment_id(client, report_experiment(report.study), uri),
        run_name="report",
        tags={"pongexp.study": report.study, "pongexp.report": "true"},
    )
    client.log_param(run.info.run_id, "games", report.games)
    client.log_artifacts(run.info.run_id, str(out))
    client.set_terminated(run.info.run_id)
    return run.info.run_id
