"""The paper's Q-network: conv torso -> FC256 | LSTM256 -> FC128 -> one Q per action."""

from __future__ import annotations

import torch
from torch import nn

# Flush denormal floats to zero (FTZ/DAZ). Adam's moment estimates of weights whose gradients
# stay tiny (most of the LSTM's input projection) sink below 1e-38, where x86 arithmetic is
# ~100x slower: flushed, a trained run's Adam step is ~10x and its LSTM update ~1.4x faster
# (docs/measurements.md). Set at import, before torch starts its thread pool, whose threads
# inherit it.
torch.set_flush_denormal(True)

HIDDEN = 256
CHANNELS_LAST = False  # no consistent gain in `pongexp bench` (docs/measurements.md)

State = tuple[torch.Tensor, torch.Tensor]


def conv_torso(in_channels: int) -> nn.Sequential:
    """conv 32 8x8/4, conv 64 4x4/2, conv 64 3x3/1, ReLU each, flattened."""
    return nn.Sequential(
        nn.Conv2d(in_channels, 32, 8, stride=4),
        nn.ReLU(),
        nn.Conv2d(32, 64, 4, stride=2),
        nn.ReLU(),
        nn.Conv2d(64, 64, 3, stride=1),
        nn.ReLU(),
        nn.Flatten(),
    )


class QNetwork(nn.Module):
    """Q-values from stacked uint8 frames.

    ``memory="none"``: ``forward(obs[B,C,H,W]) -> q[B,A]``.
    ``memory="lstm"``: ``forward(obs[T,B,C,H,W], state) -> (q[T,B,A], state)``; ``state`` is
    ``(h, c)``, each ``[1,B,256]``, and ``None`` means zeros. The caller zeroes the state of a
    game whose episode starts (acting), and replay never lets a sequence cross an episode.
    """

    def __init__(self, obs_shape: tuple[int, int, int], n_actions: int, memory: str = "none"):
        super().__init__()
        self.obs_shape = (int(obs_shape[0]), int(obs_shape[1]), int(obs_shape[2]))
        self.n_actions = n_actions
        self.memory = memory
        self.torso = conv_torso(obs_shape[0])
        with torch.no_grad():
            n_flat = self.torso(torch.zeros(1, *obs_shape)).shape[1]
        if memory == "lstm":
            self.core: nn.Module = nn.LSTM(n_flat, HIDDEN)
        else:
            self.core = nn.Sequential(nn.Linear(n_flat, HIDDEN), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(HIDDEN, 128), nn.ReLU(), nn.Linear(128, n_actions))

    @property
    def recurrent(self) -> bool:
        return self.memory == "lstm"

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """Torso features of uint8 frames [N,C,H,W]."""
        x = obs.float().div_(255.0)
        if CHANNELS_LAST:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.torso(x)

    def forward(self, obs: torch.Tensor, state: State | None = None):
        if not self.recurrent:
            return self.head(self.core(self.features(obs)))
        t, b = obs.shape[:2]
        z = self.features(obs.reshape(t * b, *obs.shape[2:])).reshape(t, b, -1)
        out, state = self.core(z, state)
        return self.head(out), state

    def initial_state(self, batch: int, device: torch.device | str = "cpu") -> State:
        """Zero LSTM state for ``batch`` sequences."""
        z = torch.zeros(1, batch, HIDDEN, device=device)
        return z, z.clone()


class ExportedPolicy(nn.Module):
    """A one-step, script-friendly wrapper with the same signature for both memories.

    ``forward(obs[B,C,H,W] uint8, h[1,B,256], c[1,B,256]) -> (q[B,A], h, c)``; for
    ``memory="none"`` the state passes through unchanged. A registered model is the wrapped
    net's ``state_dict`` plus JSON metadata (``pongexp.tracking.policy_files``); loading
    rebuilds the ``QNetwork`` and wraps it in this class, so nothing is unpickled as code.
    """

    def __init__(self, net: QNetwork):
        super().__init__()
        self.net = net
        self.recurrent = net.recurrent

    def forward(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        if self.recurrent:
            q, (h2, c2) = self.net(obs.unsqueeze(0), (h, c))
            return q.squeeze(0), h2, c2
        return self.net(obs), h, c
