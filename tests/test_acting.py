"""Acting as training, play and the benchmark share it (``actor.Actor``), against ale-py's
next-step autoreset written out by hand."""

import numpy as np
import torch

from pongexp.agent.actor import Actor


def _frames(step: int) -> np.ndarray:
    return np.full((2, 1, 1), step, np.uint8)


def _stack_q(seen: list):
    """A Q-function that records the stacks it is shown and prefers action 1 (of 3)."""

    def q_of(obs, state):
        seen.append(obs[:, :, 0, 0].tolist())
        return torch.tensor([[0.0, 1.0, 0.0]] * obs.shape[0]), state

    return q_of


def test_an_episode_end_is_followed_by_a_step_without_action_then_a_first_frame():
    # game 0 ends at step 1; game 1 is truncated at step 2; frame value = step number
    actor = Actor(2, 3, (1, 1))
    rng = np.random.default_rng(0)
    ends = [(False, False), (True, False), (False, True), (False, False), (False, False)]
    seen, stacks = [], []
    for step, (end0, end1) in enumerate(ends):
        actions, _ = actor.act(_frames(step), _stack_q(stacks), epsilon=0.0, rng=rng)
        assert actions.tolist() == [1, 1]  # greedy at ε = 0
        seen.append((actor.first.tolist(), actor.has_action.tolist()))
        done = actor.advance(np.array([end0, False]), np.array([False, end1]))
        assert done.tolist() == [end0, end1]  # each end counted once, on its own step
    firsts, acted = zip(*seen, strict=True)
    assert firsts == ([True, True], [False, False], [False, False], [True, False], [False, True])
    # the step after an end plays no action (ale-py resets the game on it)
    assert acted == ([True, True], [True, True], [False, True], [True, False], [True, True])
    # a first frame fills the stack alone; the terminal frame still belongs to its episode
    assert stacks[2] == [[0, 1, 2], [0, 1, 2]]
    assert stacks[3] == [[3, 3, 3], [1, 2, 3]]
    assert stacks[4] == [[3, 3, 4], [4, 4, 4]]


def test_a_step_without_action_that_reports_an_end_ends_nothing():
    actor = Actor(1, 2, (1, 1))
    rng = np.random.default_rng(0)
    actor.act(np.zeros((1, 1, 1), np.uint8), _stack_q([]), epsilon=0.0, rng=rng)
    assert actor.advance(np.array([True]), np.array([False])).tolist() == [True]
    actor.act(np.zeros((1, 1, 1), np.uint8), _stack_q([]), epsilon=0.0, rng=rng)
    # the autoreset step: whatever it reports, no episode of ours ended on it
    assert actor.advance(np.array([True]), np.array([True])).tolist() == [False]


def test_the_lstm_state_is_carried_and_zeroed_at_each_first_frame_and_stored_as_it_entered():
    # a Q-function whose state counts the steps since the episode began
    def counting(obs, state):
        h, c = state
        return torch.zeros(obs.shape[0], 2), (h + 1, c + 2)

    actor = Actor(2, 1, (1, 1), hidden=3)
    rng = np.random.default_rng(0)
    entered = []
    for step, end0 in enumerate([False, True, False, False]):
        actor.act(_frames(step), counting, epsilon=0.0, rng=rng)
        h, c = actor.stored_state()
        entered.append((h[:, 0].tolist(), c[:, 0].tolist()))
        actor.advance(np.array([end0, False]), np.array([False, False]))
    # game 0 ends at step 1: step 2 (no action) still carries, step 3 starts from zero
    assert [h for h, _ in entered] == [[0, 0], [1, 1], [2, 2], [0, 3]]
    assert [c for _, c in entered] == [[0, 0], [2, 2], [4, 4], [0, 6]]
    assert Actor(2, 1, (1, 1)).stored_state() is None  # no memory, nothing stored


def test_epsilon_one_picks_uniform_actions_from_the_actors_generator():
    actor = Actor(2, 1, (1, 1))
    picks = [
        actor.act(_frames(0), _stack_q([]), epsilon=1.0, rng=np.random.default_rng(7))[0].tolist()
        for _ in range(2)
    ]
    assert picks[0] == picks[1]  # the same generator state, the same choice
    rng = np.random.default_rng(0)
    drawn = np.concatenate(
        [actor.act(_frames(0), _stack_q([]), epsilon=1.0, rng=rng)[0] for _ in range(600)]
    )
    assert np.bincount(drawn, minlength=3).min() > 330  # 400 of 1,200 each expected
