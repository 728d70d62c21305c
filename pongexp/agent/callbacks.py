"""What the training loop tells those who watch it: one protocol for the run around it
(checkpoints), progress displays and the tuner's pruning.

Raising ``runtime.StopTraining`` in a callback ends the run for good (a pruned trial);
``KeyboardInterrupt`` stops it so that it resumes from its last checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable


class Callbacks:
    """Each method does nothing here: override those you need."""

    def on_resume(self, episodes: int, rewards: list[float]) -> None:
        """The run resumed from a checkpoint holding ``episodes`` episodes (their rewards)."""

    def on_episode(self, index: int, rewards: list[float]) -> None:
        """Episode ``index`` ended; ``rewards`` holds every episode's reward so far."""

    def between_episodes(self) -> None:
        """After an episode, while budget is left: the place to checkpoint."""

    def on_eval(self, evals: list[tuple[int, float]]) -> None:
        """An evaluation ended; ``evals`` holds every ``(agent step, mean reward)`` so far."""


class CallbackList(Callbacks):
    """Several callbacks, called in order."""

    def __init__(self, callbacks: Iterable[Callbacks] = ()):
        self.callbacks = list(callbacks)

    def append(self, callback: Callbacks) -> None:
        self.callbacks.append(callback)

    def on_resume(self, episodes: int, rewards: list[float]) -> None:
        for c in self.callbacks:
            c.on_resume(episodes, rewards)

    def on_episode(self, index: int, rewards: list[float]) -> None:
        for c in self.callbacks:
            c.on_episode(index, rewards)

    def between_episodes(self) -> None:
        for c in self.callbacks:
            c.between_episodes()

    def on_eval(self, evals: list[tuple[int, float]]) -> None:
        for c in self.callbacks:
            c.on_eval(evals)


class Hooks(Callbacks):
    """Callbacks from plain functions, for the few lines a test or a script needs."""

    def __init__(
        self,
        *,
        on_episode: Callable[[int, list[float]], None] | None = None,
        on_eval: Callable[[list[tuple[int, float]]], None] | None = None,
    ):
        self._on_episode, self._on_eval = on_episode, on_eval

    def on_episode(self, index: int, rewards: list[float]) -> None:
        if self._on_episode is not None:
            self._on_episode(index, rewards)

    def on_eval(self, evals: list[tuple[int, float]]) -> None:
        if self._on_eval is not None:
            self._on_eval(evals)
