"""Test games: the action statistics of ``play`` against hand-counted scripted games."""

import numpy as np
import torch
from envs import CueEnv

from pongexp.agent.play import ActionStats, play


class Scripted:
    """A policy that plays ``script[k]`` (one action per game env) at its k-th call."""

    def __init__(self, script: list[list[int]], n_actions: int = 3):
        self.script, self.n_actions, self.calls = script, n_actions, 0

    def __call__(self, obs, h, c):
        actions = torch.tensor(self.script[self.calls])
        self.calls += 1
        return torch.nn.functional.one_hot(actions, self.n_actions).float(), h, c


def test_action_changes_and_shares_count_only_the_steps_that_act():
    # CueEnv games last 5 steps; the call after a game's last step acts on nothing (next-step
    # autoreset): env 0 plays 1 there, which must not count, and the next game's first step
    # (2) is no change. Env 1 always plays 1.
    env0 = [0, 0, 1, 1, 2, 1, 2, 2, 2, 2, 0, 1]
    policy = Scripted([[a, 1] for a in env0])
    stats = ActionStats()
    rewards, _ = play(policy, CueEnv(2), games=4, seed=0, actions=stats)
    assert len(rewards) == 4
    # game g is played by env g % 2: games 0 and 2 by env 0, games 1 and 3 by env 1
    assert stats.steps.tolist() == [5, 5, 5, 5]
    assert stats.changes.tolist() == [2, 0, 1, 0]  # 0 0 1 1 2 -> 2; 2 2 2 2 0 -> 1
    assert stats.counts.tolist() == [[2, 2, 1], [0, 5, 0], [1, 0, 4], [0, 5, 0]]
    np.testing.assert_allclose(stats.change_rate, [0.5, 0.0, 0.25, 0.0])
    np.testing.assert_allclose(stats.shares, np.array([3, 12, 5]) / 20)
