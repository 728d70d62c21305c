"""Small synthetic vector envs with known answers, speaking pongexp's env interface.

Both use next-step autoreset like ale-py: after a game ends, the next ``step`` ignores its
action and returns the first frame of a new game with reward 0.
"""

from __future__ import annotations

import numpy as np

SIZE = 36  # smallest square the paper's conv torso accepts


class _Base:
    frame_shape = (SIZE, SIZE)

    def __init__(self, num_envs: int, n_actions: int, length: int):
        self.num_envs, self.n_actions, self.length = num_envs, n_actions, length
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.cue = np.zeros(num_envs, dtype=np.int64)
        self.ended = np.zeros(num_envs, dtype=bool)
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> np.ndarray:
        self.rng = np.random.default_rng(seed)
        self.t[:] = 0
        self.ended[:] = False
        self.cue = self.rng.integers(0, self.n_actions, self.num_envs)
        return self._frames()

    def _block(self, out: np.ndarray, e: int, k: int) -> None:
        w = SIZE // self.n_actions
        out[e, 4:-4, k * w : (k + 1) * w] = 255


class CueEnv(_Base):
    """Fully observable: each step shows a cue k; action k earns +1, any other 0.
    ``length`` steps per game. Optimal return = length; uniform random = length / n_actions."""

    def __init__(self, num_envs: int = 4, n_actions: int = 3, length: int = 5):
        super().__init__(num_envs, n_actions, length)

    def _frames(self) -> np.ndarray:
        out = np.zeros((self.num_envs, SIZE, SIZE), dtype=np.uint8)
        for e in range(self.num_envs):
            self._block(out, e, int(self.cue[e]))
        return out

    def step(self, actions: np.ndarray):
        n = self.num_envs
        rew = np.zeros(n, dtype=np.float32)
        term = np.zeros(n, dtype=bool)
        for e in range(n):
            if self.ended[e]:  # next-step autoreset
                self.ended[e], self.t[e] = False, 0
            else:
                rew[e] = float(actions[e] == self.cue[e])
                self.t[e] += 1
                term[e] = self.t[e] >= self.length
                self.ended[e] = term[e]
            self.cue[e] = self.rng.integers(0, self.n_actions)
        return self._frames(), rew, term, np.zeros(n, dtype=bool)


class MemoryEnv(_Base):
    """Needs memory: step 0 shows a cue (left or right block), then ``delay`` blank frames,
    then a question frame (a bar across the middle). The action at the question earns +1 if it
    names the cue, -1 otherwise; actions elsewhere earn 0. With ``delay`` >= the frame stack the
    cue is out of sight at the question: a memoryless policy scores 0 on average, a perfect
    recurrent one +1."""

    def __init__(self, num_envs: int = 8, delay: int = 6):
        super().__init__(num_envs, 2, delay + 2)
        self.delay = delay

    def _frames(self) -> np.ndarray:
        out = np.zeros((self.num_envs, SIZE, SIZE), dtype=np.uint8)
        for e in range(self.num_envs):
            if self.ended[e]:
                continue
            if self.t[e] == 0:
                self._block(out, e, int(self.cue[e]))
            elif self.t[e] == self.length - 1:
                out[e, SIZE // 2 - 3 : SIZE // 2 + 3, :] = 128
        return out

    def step(self, actions: np.ndarray):
        n = self.num_envs
        rew = np.zeros(n, dtype=np.float32)
        term = np.zeros(n, dtype=bool)
        for e in range(n):
            if self.ended[e]:
                self.ended[e], self.t[e] = False, 0
                self.cue[e] = self.rng.integers(0, 2)
                continue
            if self.t[e] == self.length - 1:
                rew[e] = 1.0 if actions[e] == self.cue[e] else -1.0
                term[e] = True
                self.ended[e] = True
            self.t[e] += 1
        return self._frames(), rew, term, np.zeros(n, dtype=bool)


def bookkeeping_config(study: str, episodes: int, checkpoint_every: int = 1):
    """A run on ``CueEnv(2)`` that makes no updates: for tests of a run's bookkeeping
    (checkpoints, metrics, how it ends), not of its learning."""
    from pongexp.config import make_config

    return make_config(
        dict(
            study=study,
            num_envs=2,
            episodes=episodes,
            total_steps=0,
            batch_size=16,
            replay_size=400,
            learning_starts=10**6,  # no updates
            checkpoint_every=checkpoint_every,
            log_every=10**9,
            register_model=False,
        )
    )


def registered_cue_runs(uri: str, study: str, cells: list[tuple[str, str, int]], episodes=3):
    """A finished, registered bookkeeping run (``bookkeeping_config`` on ``CueEnv(1)``) of
    each (algorithm, memory, seed) of ``cells`` in study ``study`` of store ``uri``: the
    tags, metrics and model versions training leaves, in seconds."""
    from pongexp.runner import Runner
    from pongexp.tracking.run import RunTracker

    for algorithm, memory, seed in cells:
        cfg = bookkeeping_config(study, episodes).replace(
            num_envs=1, algorithm=algorithm, memory=memory, seed=seed, register_model=True
        )
        res = Runner(cfg, RunTracker(cfg, uri), env=CueEnv(1), progress=False).run()
        assert res.status == "finished" and res.model_version is not None
