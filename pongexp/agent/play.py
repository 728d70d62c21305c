"""Greedy play: a policy plays N games over a vector env, seeded and reproducible."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np
import torch

from pongexp.agent.actor import Actor, LSTMState
from pongexp.agent.movie import Movie
from pongexp.agent.nets import HIDDEN

# One torch thread for the batch-16 forward pass: on 2 cores it is a little faster than two on
# a quiet machine and several times faster beside a training run, where OpenMP threads
# spin-wait for a busy core (docs/measurements.md).
EVAL_THREADS = 1


@dataclass
class ActionStats:
    """How a policy played, per game in game order: ``steps`` (agent steps), ``changes``
    (steps whose action differs from the previous step's) and ``counts`` [games, actions]."""

    steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    changes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    counts: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=np.int64))

    @property
    def change_rate(self) -> np.ndarray:
        """Action changes per step of each game (0: one action throughout)."""
        return self.changes / np.maximum(self.steps - 1, 1)

    @property
    def shares(self) -> np.ndarray:
        """The share of each action over all games' steps [actions]."""
        return self.counts.sum(0) / max(int(self.counts.sum()), 1)


class _Games:
    """The games of ``play`` as they end: game ``g`` is played by env ``g % n``, so which
    games are kept does not depend on how long they last (no bias to short games). Each env
    keeps its games' rewards and action statistics."""

    def __init__(self, n: int, games: int, n_actions: int):
        self.n, self.games = n, games
        self.quota = [len(range(e, games, n)) for e in range(n)]
        self.rewards: list[list[float]] = [[] for _ in range(n)]
        self.played: list[list[tuple[int, int, np.ndarray]]] = [[] for _ in range(n)]
        self.ret = np.zeros(n)
        self.steps = np.zeros(n, dtype=np.int64)
        self.changes = np.zeros(n, dtype=np.int64)
        self.counts = np.zeros((n, n_actions), dtype=np.int64)
        self.previous = np.full(n, -1)  # compared only within a game (never at its first step)

    def left(self) -> bool:
        return any(len(r) < q for r, q in zip(self.rewards, self.quota, strict=True))

    def acted(self, chosen: np.ndarray, first: np.ndarray, has_action: np.ndarray) -> None:
        """Count this step's actions; on the step after a game's end no game acts there."""
        self.changes += has_action & ~first & (chosen != self.previous)
        self.steps += has_action
        self.counts[np.flatnonzero(has_action), chosen[has_action]] += 1
        self.previous = chosen

    def rewarded(self, rewards: np.ndarray, has_action: np.ndarray, done: np.ndarray) -> None:
        """Add this step's rewards; keep the games that ended, up to each env's quota."""
        self.ret += rewards * has_action
        for e in np.flatnonzero(done):
            if len(self.rewards[e]) < self.quota[e]:
                self.rewards[e].append(float(self.ret[e]))
                self.played[e].append(
                    (int(self.steps[e]), int(self.changes[e]), self.counts[e].copy())
                )
            self.ret[e] = 0.0
            self.steps[e], self.changes[e], self.counts[e] = 0, 0, 0

    def in_order(self, actions: ActionStats | None) -> np.ndarray:
        """The rewards in game order; ``actions`` filled with the games' statistics."""
        n, order = self.n, range(self.games)
        if actions is not None:
            games = [self.played[g % n][g // n] for g in order]
            actions.steps = np.array([p[0] for p in games])
            actions.changes = np.array([p[1] for p in games])
            actions.counts = np.array([p[2] for p in games])
        return np.array([self.rewards[g % n][g // n] for g in order])


def play(
    policy,
    env,
    games: int,
    *,
    seed: int,
    frame_stack: int = 4,
    epsilon: float = 0.0,
    record: bool = False,
    actions: ActionStats | None = None,
) -> tuple[np.ndarray, Movie | None]:
    """Play ``games`` games; returns (rewards in game order, game 0's ``Movie`` if ``record``).

    ``policy(obs[B,K,H,W] uint8, h, c) -> (q, h, c)`` is an ``ExportedPolicy`` (a registered
    model loads as one, ``policy_load.load_policy``). Game ``g`` is played by env ``g % num_envs``.
    An ``ActionStats`` passed as ``actions`` is filled with the games' action statistics.
    ``record`` films game 0 on the env's ``screen()`` twin (a ``PongScreen``), given the same
    seed and actions: what the agent sees, the actions and the random streams are unchanged.
    """
    n = env.num_envs
    played = _Games(n, games, env.n_actions)
    rng = np.random.default_rng(seed)  # exploration's, when epsilon > 0
    frames = env.reset(seed=seed)
    actor = Actor(n, frame_stack, env.frame_shape, hidden=HIDDEN)  # h, c: zeros without memory

    def q_of(obs: torch.Tensor, state: LSTMState | None) -> tuple[torch.Tensor, LSTMState]:
        assert state is not None
        q, h, c = policy(obs, *state)
        return q, (h, c)

    screen = env.screen() if record else None
    movie = None
    if screen is not None:
        movie = Movie(screen.step_ms)
        movie.add(screen.reset(seed), frames[0])
    with torch.inference_mode():
        while played.left():
            chosen, _ = actor.act(frames, q_of, epsilon=epsilon, rng=rng)
            has_action = actor.has_action
            played.acted(chosen, actor.first, has_action)
            frames, rew, term, trunc = env.step(chosen)
            if movie is not None and not played.rewards[0]:  # game 0 is still on
                _film(screen, movie, int(chosen[0]), frames[0], float(rew[0]))
            played.rewarded(rew, has_action, actor.advance(term, trunc))
    if screen is not None and movie is not None:
        screen.close()
        movie.finish()
    return played.in_order(actions), movie


def _film(screen, movie: Movie, action: int, view: np.ndarray, reward: float) -> None:
    """Step game 0's screen twin with game 0's action; add its picture to ``movie``."""
    picture, twin_reward = screen.step(action)
    if twin_reward != reward:  # the twin left game 0's course: the film would not be the game
        raise RuntimeError(
            f"the filmed game left game 0 at step {movie.steps}: reward {twin_reward} "
            f"against {reward}"
        )
    movie.add(picture, view, reward)


# the env settings a registered model's metadata records (``registry.policy_meta``)
ENV_KEYS = ("game", "frame_skip", "repeat_action_probability", "max_episode_frames")


def env_config(meta: dict):
    """The config of the env a model's metadata names, checked as any config (ConfigError)."""
    from pongexp.config import make_config

    return make_config({k: meta[k] for k in ENV_KEYS if k in meta})


def env_for(meta: dict, num_envs: int):
    """A Pong vector env with the settings a registered model was trained with."""
    from pongexp.agent.env import PongVecEnv

    return PongVecEnv(env_config(meta), num_envs)


@contextlib.contextmanager
def torch_threads_set(threads: int):
    """Run the block on ``threads`` torch threads (0: unchanged), then restore the setting."""
    before = torch.get_num_threads()
    try:
        if threads:
            torch.set_num_threads(threads)
        yield
    finally:
        torch.set_num_threads(before)


def play_net(net, env, games: int, *, seed: int, torch_threads: int = EVAL_THREADS) -> np.ndarray:
    """Rewards of ``games`` greedy games of a training ``QNetwork`` (a CPU fp32 copy plays)."""
    import copy

    from pongexp.agent.nets import ExportedPolicy

    policy = ExportedPolicy(copy.deepcopy(net).cpu().float()).eval()
    with torch_threads_set(torch_threads):
        rewards, _ = play(policy, env, games, seed=seed, frame_stack=net.obs_shape[0])
    return rewards
