"""Learning curves of the archived learning runs in this folder, by agent step.

    .venv/bin/python results/learning/plot_curves.py   # -> results/learning/curves.png

Each subfolder is a `pongexp export` archive of one run, or (a run stopped by hand, which has
no archive) its `episodes.csv` and `evals.csv`; the figure shows the mean reward of the last 20
training episodes and the evaluations during training (greedy games)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent


def history(metrics: dict, key: str) -> np.ndarray:
    """[(step, value)] of one metric, by step."""
    return np.array(sorted((s, v) for s, _, v in metrics.get(key, [])), dtype=float)


def from_csv(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(episode rewards, their agent steps, [(step, eval mean)]) of a stopped run's CSVs."""
    eps = list(csv.DictReader((folder / "episodes.csv").open()))
    evs = list(csv.DictReader((folder / "evals.csv").open()))
    rewards = np.array([float(r["reward"]) for r in eps])
    steps = np.array([float(r["agent_steps"]) for r in eps])
    ev = np.array([(float(r["agent_steps"]), float(r["eval_reward_mean"])) for r in evs])
    return rewards, steps, ev


def runs():
    """(label, episode rewards, their agent steps, evaluations) of every run in this folder."""
    for folder in sorted(p for p in HERE.iterdir() if p.is_dir()):
        if (folder / "manifest.json").is_file():
            for run in sorted((folder / "runs").iterdir()):
                metrics = json.loads((run / "metrics.json").read_text())
                yield (
                    folder.name,
                    history(metrics, "episode_reward")[:, 1],
                    history(metrics, "episode_steps")[:, 1],
                    history(metrics, "eval_reward_mean"),
                )
        elif (folder / "episodes.csv").is_file():
            yield (folder.name, *from_csv(folder))


def main() -> None:
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, rewards, steps, ev in runs():
        mean20 = np.convolve(rewards, np.ones(20) / 20, mode="valid")
        (line,) = ax.plot(steps[19:], mean20, label=f"{name}: last 20 episodes")
        if len(ev):
            ax.plot(
                ev[:, 0],
                ev[:, 1],
                "o",
                color=line.get_color(),
                ms=4,
                label=f"{name}: evaluation (8 greedy games)",
            )
    ax.axhline(15, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("agent steps")
    ax.set_ylabel("reward per game")
    ax.set_title("Learning runs on Pong, studies/fast.toml, seed 0")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(HERE / "curves.png", dpi=110)


if __name__ == "__main__":
    main()
