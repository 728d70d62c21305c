"""Acting in a vector env with next-step autoreset, written once for training, play and the
benchmark: frame stacks, the LSTM state carried from step to step, and the greedy or
ε-greedy choice.

After a game's last step, ale-py's next step ignores the action and returns the new
episode's first frame: on that step the game has no action (``has_action`` False), and its
frame is a first one (``first``: the frame stack starts over, the LSTM state is zeroed).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

# An LSTM's (h, c), each [1, B, hidden]; None for a net without memory.
LSTMState = tuple[torch.Tensor, torch.Tensor]
# Q-values [B, A] of stacked uint8 observations [B, K, H, W] and the state entering the step,
# with the state after it.
QFunction = Callable[[torch.Tensor, LSTMState | None], tuple[torch.Tensor, LSTMState | None]]


def epsilon_greedy(
    greedy: np.ndarray, *, eps: float, rng: np.random.Generator, n_actions: int
) -> np.ndarray:
    """``greedy`` with each entry replaced, with probability ``eps``, by a uniform action."""
    explore = rng.random(len(greedy)) < eps
    if explore.any():
        greedy = greedy.copy()
        greedy[explore] = rng.integers(0, n_actions, int(explore.sum()))
    return greedy


class FrameStacker:
    """The last ``k`` frames of each game; at a game's first frame the stack is that frame k times.

    This is the same rule the replay uses when it rebuilds a stack (indices clamped to the
    episode's first frame), so acting and learning see identical observations.
    """

    def __init__(self, num_envs: int, k: int, frame_shape: tuple[int, int]):
        self.stack = np.zeros((num_envs, k, *frame_shape), dtype=np.uint8)

    def push(self, frames: np.ndarray, first: np.ndarray) -> np.ndarray:
        """Add the newest frames; ``first`` marks games whose frame starts an episode."""
        self.stack[:, :-1] = self.stack[:, 1:]
        self.stack[:, -1] = frames
        if first.any():
            self.stack[first] = frames[first, None]
        return self.stack


class Actor:
    """Chooses the actions of ``num_envs`` games, one step of all of them per ``act``.

    ``hidden`` > 0 carries an LSTM state of that size (zero at each episode's first frame);
    ``state_in`` is the state that entered the last step, which replay stores with it.
    """

    def __init__(
        self,
        num_envs: int,
        frame_stack: int,
        frame_shape: tuple[int, int],
        *,
        hidden: int = 0,
        device: torch.device | str = "cpu",
    ):
        self.stacker = FrameStacker(num_envs, frame_stack, frame_shape)
        self.device = torch.device(device)
        self.first = np.ones(num_envs, dtype=bool)
        self.has_action = np.ones(num_envs, dtype=bool)
        self.state: LSTMState | None = None
        if hidden:
            zero = torch.zeros(1, num_envs, hidden, device=self.device)
            self.state = (zero, zero.clone())
        self.state_in: LSTMState | None = None

    def act(
        self, frames: np.ndarray, q_of: QFunction, *, epsilon: float, rng: np.random.Generator
    ) -> tuple[np.ndarray, torch.Tensor]:
        """The actions for this step's ``frames`` (ε-greedy over ``q_of``'s Q-values, drawn
        from ``rng``) and the Q-values; ``first`` and ``has_action`` describe this step until
        ``advance``."""
        stack = self.stacker.push(frames, self.first)
        self.state_in = self._carried(self.state)
        q, self.state = q_of(torch.from_numpy(stack).to(self.device), self.state_in)
        greedy = q.argmax(-1).cpu().numpy()
        return epsilon_greedy(greedy, eps=epsilon, rng=rng, n_actions=q.shape[-1]), q

    def stored_state(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The LSTM state that entered the last step, [B, hidden] each, as replay stores it."""
        if self.state_in is None:
            return None
        return self.state_in[0][0].cpu().numpy(), self.state_in[1][0].cpu().numpy()

    def _carried(self, state: LSTMState | None) -> LSTMState | None:
        """``state`` carried into this step: zero for the games whose frame is a first one."""
        if state is None:
            return None
        keep = torch.from_numpy(~self.first).to(state[0].device).float().view(1, -1, 1)
        return state[0] * keep, state[1] * keep

    def advance(self, terminated: np.ndarray, truncated: np.ndarray) -> np.ndarray:
        """Take this step's ends; returns which games ended an episode (a step with an
        action and a terminal or truncated result)."""
        done = (terminated | truncated) & self.has_action
        self.first = ~self.has_action  # a frame after an episode's last one starts a new one
        self.has_action = ~done
        return done
