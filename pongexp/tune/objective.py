"""The value of a tuning trial and its pruning: the objectives (``train_reward``, ``eval``,
``eval_curve``), the hooks that report them to Optuna while training and prune, and the error
of a trial that cannot give a value."""

from __future__ import annotations

from pongexp.agent.callbacks import Callbacks
from pongexp.config import RunConfig
from pongexp.runtime import StopTraining
from pongexp.stats import recent_mean
from pongexp.tracking.store import TAG
from pongexp.tune.config import TuneSpec


class Reporter(Callbacks):
    """The trial's pruning callbacks: report the
    objective's intermediate value and prune. ``train_reward`` and ``eval`` report the
    training curve every ``report_every`` episodes (step = episode index), ``eval_curve`` its
    value so far at each evaluation (step = agent step, as ``eval_step`` aligns it)."""

    def __init__(self, trial, spec: TuneSpec, eval_every: int = 0):
        self.trial, self.spec, self.eval_every = trial, spec, eval_every
        self.pruned_at: tuple[str, int] | None = None  # (tag, episode or agent step)

    def on_episode(self, index: int, rewards: list[float]) -> None:
        if self.spec.objective == "eval_curve" or (index + 1) % self.spec.report_every:
            return
        self._report(training_value(rewards, self.spec.last_k), index, "episode")

    def on_eval(self, evals: list[tuple[int, float]]) -> None:
        if self.spec.objective == "eval_curve":
            self._report(curve_value(evals), eval_step(evals, self.eval_every), "step")

    def _report(self, value: float, step: int, unit: str) -> None:
        self.trial.report(value, step=step)
        if self.trial.should_prune():
            self.pruned_at = (f"{TAG}pruned_at_{unit}", step)
            self.trial.set_user_attr("pruned_at", f"{unit} {step:,}")
            raise StopTraining(f"pruned at {unit} {step} (value {value:+.2f})")


def eval_step(evals: list[tuple[int, float]], every: int) -> int:
    """The step the last of ``evals`` is reported at: the multiple of ``every`` it was scheduled
    for (it runs at the first vector step past it, a few agent steps later); the evaluation of
    the final net after the last scheduled one at its own step. Optuna's pruners compare trials
    at equal steps only, so unaligned steps would leave a trial judged against none or one."""
    step = evals[-1][0]
    if not every:
        return step
    scheduled = step - step % every
    return scheduled if len(evals) < 2 or scheduled > evals[-2][0] else step


class NoResult(RuntimeError):
    """A trial that cannot give a value (e.g. no episode finished); it ends FAIL."""


def training_value(rewards: list[float], last_k: int) -> float:
    """The ``train_reward`` objective: the mean of the last ``last_k`` training episodes."""
    if not rewards:
        raise NoResult("no training episode finished within the trial budget")
    return recent_mean(rewards, last_k)


def curve_value(evals: list[tuple[int, float]]) -> float:
    """The ``eval_curve`` objective: the mean of the evaluations during training (the area
    under the evaluation curve per evaluation), which rewards learning early and well."""
    if not evals:
        raise NoResult("no evaluation during training within the trial budget")
    return sum(v for _, v in evals) / len(evals)


def evaluate_net(net, cfg: RunConfig, games: int, seed: int) -> float:
    """Mean reward of ``games`` greedy Pong games played by ``net`` (a copy, on the CPU)."""
    from pongexp.agent.env import PongVecEnv
    from pongexp.agent.play import play_net

    env = PongVecEnv(cfg, min(games, max(cfg.num_envs, 1)))
    try:
        return float(play_net(net, env, games, seed=seed).mean())
    finally:
        env.close()
