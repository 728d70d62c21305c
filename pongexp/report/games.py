"""A registered model's test games: loaded without unpickling, checked against the env, played
greedily; GIFs of a game."""

from __future__ import annotations

import numpy as np

from pongexp.agent.play import EVAL_THREADS, ActionStats, env_for, play, torch_threads_set


def check_fits(meta: dict, env, model_uri: str) -> None:
    """Raise ModelLoadError unless the model takes the env's observations and acts in its
    action set: a model for another shape or game would fail mid-game, play the wrong
    actions silently, or play a game that never ends."""
    from pongexp.tracking.registry import ModelLoadError

    want = [int(meta.get("obs_shape", [4])[0]), *env.frame_shape]
    if list(meta.get("obs_shape", [])) != want or meta.get("n_actions") != env.n_actions:
        raise ModelLoadError(
            f"cannot play model {model_uri!r}: it takes observations {meta.get('obs_shape')} "
            f"and {meta.get('n_actions')} actions, and {meta.get('game', '?')!r} here gives "
            f"{want} and {env.n_actions}"
        )


def evaluate_model(
    model_uri: str,
    *,
    games: int = 100,
    seed: int = 0,
    tracking_uri: str | None = None,
    num_envs: int = 16,
    record: bool = False,
    torch_threads: int = EVAL_THREADS,
    actions: ActionStats | None = None,
) -> tuple[np.ndarray, list[np.ndarray], dict]:
    """Play ``games`` greedy test games with a registered model; (rewards, frames, metadata).

    The forward pass runs on ``torch_threads`` threads (0: torch's default) while ale-py steps
    the games on its own threads; the previous setting is restored afterwards. ``actions``
    (optional) is filled with the games' action statistics."""
    from pongexp.config import ConfigError
    from pongexp.tracking.registry import ModelLoadError, load_policy

    pol = load_policy(model_uri, tracking_uri)
    try:  # the settings come from the model's files: name the model, not a bare key
        env = env_for(pol.meta, min(num_envs, games))
    except ConfigError as e:
        raise ModelLoadError(
            f"cannot play model {model_uri!r}: a setting it was trained with is refused: {e}"
        ) from None
    try:
        check_fits(pol.meta, env, model_uri)
        with torch_threads_set(torch_threads):
            frame_stack = int(pol.meta.get("obs_shape", [4])[0])
            rewards, movie = play(
                pol.module, env, games, seed, frame_stack, record=record, actions=actions
            )
    finally:
        env.close()
    return rewards, movie, pol.meta


def check_writable(path: str) -> None:
    """Raise a one-line ConfigError unless a file can be written at ``path`` (its folder
    exists and is writable, and it is not itself a folder)."""
    import os
    from pathlib import Path

    from pongexp.config import ConfigError

    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise ConfigError(f"--gif {path!r} is a folder, not a file name")
    if p.suffix.lower() != ".gif":
        raise ConfigError(f"--gif {path!r}: the file name must end in .gif")
    if not parent.is_dir():
        raise ConfigError(f"--gif {path!r}: folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"--gif {path!r}: folder {str(parent)!r} is not writable")


def save_gif(
    frames: list[np.ndarray], path: str, *, scale: int = 3, every: int = 2, max_frames: int = 900
) -> None:
    """An animated GIF of grayscale frames (every ``every``-th, at most ``max_frames``)."""
    from PIL import Image

    pick = frames[::every][:max_frames]
    imgs = [
        Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST)
        for f in pick
    ]
    if not imgs:
        return
    from pathlib import Path

    from pongexp.config import ConfigError

    try:
        imgs[0].save(
            path, save_all=True, append_images=imgs[1:], duration=1000 // 30 * every, loop=0
        )
    except OSError as e:  # a full disk: the games' figures are printed all the same
        Path(path).unlink(missing_ok=True)
        raise ConfigError(f"--gif {path!r} cannot be written: {e.strerror or e}") from None
