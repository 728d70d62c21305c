"""Checks of a valid RunConfig against the machine that is about to run it.

A config can be valid and still not run here: ``device = "cuda"`` on a machine whose torch sees
no GPU, or a replay buffer larger than the memory available. These are checked before any
store is touched, so the user gets one line instead of a traceback minutes later. (They are not
part of config validation: a study queued on a laptop may be meant for GPU workers.)
"""

from __future__ import annotations

from pongexp.config import ConfigError, RunConfig

FRAME_BYTES = 80 * 64  # one stored uint8 frame (env.PongVecEnv.frame_shape)
ENTRY_EXTRA_BYTES = 16  # action, reward, flags
LSTM_STATE_BYTES = 2 * 256 * 4  # (h, c) float32 stored with each entry


def replay_bytes(cfg: RunConfig) -> int:
    """About how many bytes the replay buffer of ``cfg`` allocates."""
    per = FRAME_BYTES + ENTRY_EXTRA_BYTES + (LSTM_STATE_BYTES if cfg.memory == "lstm" else 0)
    return cfg.replay_size * per


def available_memory() -> int | None:
    """MemAvailable of /proc/meminfo in bytes, or None where it cannot be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_device(cfg: RunConfig) -> None:
    if cfg.device != "cuda":
        return
    import torch

    if not torch.cuda.is_available():
        raise ConfigError("device: cuda requested but torch sees no GPU here (use auto or cpu)")


def check_memory(cfg: RunConfig) -> None:
    need, have = replay_bytes(cfg), available_memory()
    if have is not None and need > have:
        raise ConfigError(
            f"replay_size: {cfg.replay_size:,} entries need about {need / 2**30:.1f} GiB, "
            f"this machine has {have / 2**30:.1f} GiB available"
        )


def check_cell(cfg: RunConfig) -> None:
    """Raise a one-line ConfigError if ``cfg`` cannot run on this machine."""
    check_device(cfg)
    check_memory(cfg)
