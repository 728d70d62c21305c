"""Vectorised Atari Pong with the paper's preprocessing.

The training loop talks to any ``VecEnv`` (tests use small synthetic ones). Autoreset is
"next step": after a game ends, the next ``step`` ignores that game's action and returns the
first frame of a new game with reward 0. Frame stacking is done by the caller
(``actor.FrameStacker``) so that replay can store each frame once.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from pongexp.config import RunConfig


class VecEnv(Protocol):
    """``num_envs`` games stepped together, each frame (H, W) uint8."""

    num_envs: int
    frame_shape: tuple[int, int]
    n_actions: int

    def reset(self, seed: int) -> np.ndarray:
        """Start every game (game i seeded ``seed + i``); the first frames [num_envs, H, W]."""
        ...

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(frames, rewards, terminated, truncated) of one step of every game."""
        ...


# The ALE renders 210x160. We ask it for 105x64 (a 2x / 2.5x area resize in C++) and crop
# rows 17:97, the playing field between the score bar and the bottom wall: 80x64.
_RAW_H, _RAW_W = 105, 64
_CROP = slice(17, 97)

# The ALE's own screen: 210x160 RGB, each agent step's last emulator frame (no max over two).
SCREEN_SHAPE = (210, 160, 3)
FRAMES_PER_SECOND = 60  # the Atari's frame rate: an agent step lasts frame_skip / 60 s
# the rows of the screen that the agent's 80 rows are cut from: 34-194 (2 screen rows each)
VIEW_TOP = _CROP.start * SCREEN_SHAPE[0] // _RAW_H


def _ale_vector_env(cfg: RunConfig, num_envs: int, num_threads: int, *, screen: bool):
    """ale-py's C++ vector env with the run's settings: the agent's grayscale 105x64 frames,
    or (``screen``) the colour screen. Neither changes the games: the emulator, its seeding,
    the no-op starts and sticky actions are the same, only the returned picture differs."""
    from ale_py.vector_env import AtariVectorEnv

    height, width = SCREEN_SHAPE[:2] if screen else (_RAW_H, _RAW_W)
    return AtariVectorEnv(
        cfg.game,
        num_envs,
        num_threads=num_threads,
        img_height=height,
        img_width=width,
        stack_num=1,
        grayscale=not screen,
        maxpool=not screen,
        frameskip=cfg.frame_skip,
        repeat_action_probability=cfg.repeat_action_probability,
        max_num_frames_per_episode=cfg.max_episode_frames,
        noop_max=cfg.noop_max,
        reward_clipping=False,  # true score: agent points - opponent points
        episodic_life=False,
        autoreset_mode="NextStep",
    )


class PongVecEnv:
    """``num_envs`` Pong games in ale-py's C++ vector env, grayscale, cropped, 80x64."""

    frame_shape = (80, 64)

    def __init__(self, cfg: RunConfig, num_envs: int | None = None, num_threads: int = 0):
        self.cfg = cfg
        self.num_envs = num_envs or cfg.num_envs
        self._env = _ale_vector_env(cfg, self.num_envs, num_threads, screen=False)
        self.n_actions = int(self._env.single_action_space.n)

    def screen(self) -> PongScreen:
        """A twin of game 0 that shows the emulator's colour screen (``PongScreen``)."""
        return PongScreen(self.cfg)

    def reset(self, seed: int) -> np.ndarray:
        """Start every game; game i is seeded with ``seed + i``."""
        obs, _ = self._env.reset(seed=np.arange(self.num_envs) + seed)
        return np.ascontiguousarray(obs[:, 0, _CROP])

    def step(self, actions: np.ndarray):
        """Step every game once; see the module docstring for the autoreset rule."""
        obs, rew, term, trunc, _ = self._env.step(actions)
        return (
            np.ascontiguousarray(obs[:, 0, _CROP]),
            rew.astype(np.float32),
            term.astype(bool),
            trunc.astype(bool),
        )

    def close(self) -> None:
        self._env.close()


class PongScreen:
    """Game 0 of a ``PongVecEnv`` again, in a one-game env of its settings that returns the
    emulator's 210x160 colour screen: given game 0's seed and actions it plays the same game,
    step for step (the recorder checks each step's reward against game 0's)."""

    def __init__(self, cfg: RunConfig):
        self._env = _ale_vector_env(cfg, 1, 1, screen=True)
        self.step_ms = 1000 * cfg.frame_skip / FRAMES_PER_SECOND

    def reset(self, seed: int) -> np.ndarray:
        """Start the game as game 0 of ``PongVecEnv.reset(seed)``; its first screen."""
        obs, _ = self._env.reset(seed=np.array([seed]))
        return obs[0, 0]

    def step(self, action: int) -> tuple[np.ndarray, float]:
        """One agent step; (the screen after it, its reward)."""
        obs, rew, _, _, _ = self._env.step(np.array([action], dtype=np.int64))
        return obs[0, 0], float(rew[0])

    def close(self) -> None:
        self._env.close()


def make_env(cfg: RunConfig) -> PongVecEnv:
    """The environment a RunConfig asks for."""
    return PongVecEnv(cfg)
