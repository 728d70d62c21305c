"""Learning curves of the archived learning runs in this folder, by agent step.

    .venv/bin/python results/learning/plot_curves.py   # -> results/learning/curves.png

Each subfolder is a `pongexp export` archive of one run; the figure shows the mean reward of
the last 20 training episodes and the evaluations during training (greedy games)."""

from __future__ import annotations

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


def main() -> None:
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for archive in sorted(p for p in HERE.iterdir() if (p / "manifest.json").is_file()):
        for run in sorted((archive / "runs").iterdir()):
            metrics = json.loads((run / "metrics.json").read_text())
            rewards = history(metrics, "episode_reward")[:, 1]
            steps = history(metrics, "episode_steps")[:, 1]
            mean20 = np.convolve(rewards, np.ones(20) / 20, mode="valid")
            (line,) = ax.plot(steps[19:], mean20, label=f"{archive.name}: last 20 episodes")
            ev = history(metrics, "eval_reward_mean")
            if len(ev):
                ax.plot(
                    ev[:, 0],
                    ev[:, 1],
                    "o",
                    color=line.get_color(),
                    ms=4,
                    label=f"{archive.name}: evaluation (8 greedy games)",
                )
    ax.axhline(15, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("agent steps")
    ax.set_ylabel("reward per game")
    ax.set_title("Learning runs on Pong, studies/fast.toml, seed 0")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(HERE / "curves.png", dpi=110)


if __name__ == "__main__":
    main()
