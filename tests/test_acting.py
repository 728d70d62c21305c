"""The acting bookkeeping that training, evaluation and the benchmark share (``env.Acting``),
against ale-py's next-step autoreset written out by hand."""

import numpy as np

from pongexp.agent.env import Acting


def test_an_episode_end_is_followed_by_a_step_without_action_then_a_first_frame():
    # game 0 ends at step 1; game 1 is truncated at step 2; frame value = step number
    acting = Acting(2, 3, (1, 1))
    ends = [(False, False), (True, False), (False, True), (False, False), (False, False)]
    seen = []
    for step, (end0, end1) in enumerate(ends):
        stack = acting.observe(np.full((2, 1, 1), step, np.uint8))
        seen.append((acting.first.tolist(), acting.has_action.tolist(), stack[:, :, 0, 0].tolist()))
        done = acting.advance(np.array([end0, False]), np.array([False, end1]))
        assert done.tolist() == [end0, end1]  # each end counted once, on its own step
    firsts, actions, stacks = zip(*seen, strict=True)
    assert firsts == ([True, True], [False, False], [False, False], [True, False], [False, True])
    # the step after an end plays no action (ale-py resets the game on it)
    assert actions == ([True, True], [True, True], [False, True], [True, False], [True, True])
    # a first frame fills the stack alone; the terminal frame still belongs to its episode
    assert stacks[2] == [[0, 1, 2], [0, 1, 2]]
    assert stacks[3] == [[3, 3, 3], [1, 2, 3]]
    assert stacks[4] == [[3, 3, 4], [4, 4, 4]]


def test_a_step_without_action_that_reports_an_end_ends_nothing():
    acting = Acting(1, 2, (1, 1))
    acting.observe(np.zeros((1, 1, 1), np.uint8))
    assert acting.advance(np.array([True]), np.array([False])).tolist() == [True]
    acting.observe(np.zeros((1, 1, 1), np.uint8))
    # the autoreset step: whatever it reports, no episode of ours ended on it
    assert acting.advance(np.array([True]), np.array([True])).tolist() == [False]
