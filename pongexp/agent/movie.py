"""A recorded game: the emulator's colour screen and the agent's view, step by step, with its
score. ``play(record=True)`` fills one; ``report.games.save_gif`` writes it out."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Frames kept of one game at most: a longer game keeps every 2nd, 4th, ... agent step, so
# the whole game (its final score included) fits in a bounded GIF and in bounded memory
# (a frame is 100 kB in memory, ~0.3 kB in the GIF).
MAX_FRAMES = 2000


@dataclass
class Movie:
    """One game: ``screens`` (the ALE's 210x160 RGB screen) and ``views`` (the newest frame the
    agent sees, 80x64 grayscale) of every ``every``-th agent step, the last step always kept;
    ``won`` / ``lost`` the points of the agent and of its opponent; ``step_ms`` the time of
    one agent step in the game."""

    step_ms: float
    max_frames: int = MAX_FRAMES
    every: int = 1
    steps: int = 0
    won: int = 0
    lost: int = 0
    screens: list[np.ndarray] = field(default_factory=list)
    views: list[np.ndarray] = field(default_factory=list)
    _last: tuple[np.ndarray, np.ndarray] | None = None

    def add(self, screen: np.ndarray, view: np.ndarray, reward: float = 0.0) -> None:
        """The picture after an agent step (or at the game's start) and that step's reward."""
        self.won += int(reward > 0)
        self.lost += int(reward < 0)
        self._last = (screen.copy(), view.copy())
        if self.steps % self.every == 0:  # the kept steps: the multiples of ``every``
            self.screens.append(self._last[0])
            self.views.append(self._last[1])
            if len(self.screens) > self.max_frames:  # every 2nd of them: the multiples of 2x
                self.screens, self.views = self.screens[::2], self.views[::2]
                self.every *= 2
        self.steps += 1

    def finish(self) -> None:
        """Keep the last step's picture (the final score) where the spacing skipped it."""
        if self._last is not None and (self.steps - 1) % self.every:
            self.screens.append(self._last[0])
            self.views.append(self._last[1])
        self._last = None

    @property
    def reward(self) -> int:
        """The game's reward: agent points minus opponent points."""
        return self.won - self.lost

    @property
    def frame_ms(self) -> float:
        """How long each kept frame stands for in the game."""
        return self.every * self.step_ms
