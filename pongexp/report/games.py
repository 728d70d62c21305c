"""A registered model's test games: loaded without unpickling, checked against the env, played
greedily; GIFs of a game."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pongexp.agent.movie import Movie
from pongexp.agent.play import EVAL_THREADS, ActionStats, env_for, play, torch_threads_set
from pongexp.report.models import ModelEntry


def check_fits(meta: dict, env, model_uri: str) -> None:
    """Raise ModelLoadError unless the model takes the env's observations and acts in its
    action set: a model for another shape or game would fail mid-game, play the wrong
    actions silently, or play a game that never ends."""
    from pongexp.tracking.policy_files import ModelLoadError

    want = [int(meta.get("obs_shape", [4])[0]), *env.frame_shape]
    if list(meta.get("obs_shape", [])) != want or meta.get("n_actions") != env.n_actions:
        raise ModelLoadError(
            f"cannot play model {model_uri!r}: it takes observations {meta.get('obs_shape')} "
            f"and {meta.get('n_actions')} actions, and {meta.get('game', '?')!r} here gives "
            f"{want} and {env.n_actions}"
        )


TEST_ENVS = 16  # test games stepped together


def evaluate_model(
    model_uri: str,
    *,
    games: int = 100,
    seed: int = 0,
    tracking_uri: str | None = None,
    num_envs: int = TEST_ENVS,
    record: bool = False,
    torch_threads: int = EVAL_THREADS,
    actions: ActionStats | None = None,
    keep: int | None = None,
) -> tuple[np.ndarray, Movie | None, dict]:
    """Play ``games`` greedy test games with a registered model, ``min(num_envs, games)`` at
    a time; (rewards, game 0's ``Movie`` if ``record``, metadata).

    ``keep`` plays only the first ``keep`` of those games, in the same batch, so that they
    are the same games, step for step. The forward pass runs on ``torch_threads`` threads (0:
    torch's default) while ale-py steps the games on its own threads; the previous setting is
    restored afterwards. ``actions`` (optional) is filled with the games' action statistics."""
    from pongexp.config import ConfigError
    from pongexp.tracking.policy_files import ModelLoadError
    from pongexp.tracking.policy_load import load_policy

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
                pol.module,
                env,
                min(keep or games, games),
                seed=seed,
                frame_stack=frame_stack,
                record=record,
                actions=actions,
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


GAP = 8  # black columns between the screen and the agent's view
COLOURS = 16  # the GIF's palette: Pong's screen has 5 colours, the view's grays the rest


def movie_frame(movie: Movie, i: int) -> np.ndarray:
    """Kept step ``i`` as one RGB picture: the emulator's screen, and beside it the agent's
    view scaled 2x at the rows of the screen it is cut from (the field below the score)."""
    from pongexp.agent.env import VIEW_TOP

    screen, view = movie.screens[i], movie.views[i]
    height, width = screen.shape[:2]
    top = min(VIEW_TOP, max(0, height - 2 * view.shape[0]))
    frame = np.zeros((height, width + GAP + 2 * view.shape[1], 3), np.uint8)
    frame[:, :width] = screen
    frame[top : top + 2 * view.shape[0], width + GAP :] = view.repeat(2, 0).repeat(2, 1)[..., None]
    return frame


def gif_bytes(movie: Movie) -> bytes:
    """``movie`` as an animated GIF, in real time, with one palette of at most ``COLOURS``
    colours for every frame (no dithering: flat colours take a few hundred bytes a frame)."""
    import io

    from PIL import Image

    n = len(movie.screens)
    sample = [movie_frame(movie, i) for i in range(0, n, max(1, n // 32))]
    palette = Image.fromarray(np.concatenate(sample)).quantize(
        COLOURS, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE
    )
    imgs = [
        Image.fromarray(movie_frame(movie, i)).quantize(palette=palette, dither=Image.Dither.NONE)
        for i in range(n)
    ]
    buf = io.BytesIO()
    imgs[0].save(
        buf,
        "GIF",
        save_all=True,
        append_images=imgs[1:],
        duration=round(movie.frame_ms, -1),  # GIF delays are in 1/100 s
        loop=0,
    )
    return buf.getvalue()


def describe_movie(movie: Movie) -> str:
    """The filmed game in words: score, reward, length and spacing of its frames."""
    nth = {1: "", 2: "2nd "}.get(movie.every, f"{movie.every}th ")
    each = f"every {nth}step"
    return (
        f"{movie.won}-{movie.lost} ({movie.reward:+d}), {movie.steps - 1:,} agent steps, "
        f"{len(movie.screens):,} frames ({each})"
    )


def save_gif(movie: Movie, path: str) -> None:
    """Write ``movie`` as an animated GIF (``gif_bytes``) to ``path``; a full disk is one
    ConfigError line and no partial file."""
    from pathlib import Path

    from pongexp.config import ConfigError

    data = gif_bytes(movie)
    try:
        Path(path).write_bytes(data)
    except OSError as e:  # a full disk: the games' figures are printed all the same
        Path(path).unlink(missing_ok=True)
        raise ConfigError(f"--gif {path!r} cannot be written: {e.strerror or e}") from None


@dataclass(frozen=True)
class ShownGame:
    """A GIF of the report: test game 0 of one model, filmed (``record_game``)."""

    method: str
    seed: int
    version: str
    won: int
    lost: int
    gif: bytes
    artifact: str  # where it is kept on the model's training run

    @property
    def reward(self) -> int:
        return self.won - self.lost

    @property
    def caption(self) -> str:
        return (
            f"{self.method} seed {self.seed} (v{self.version}): test game 0, "
            f"{self.won}-{self.lost} ({self.reward:+d})"
        )


def record_game(client, m: ModelEntry, *, games: int, seed: int, uri: str) -> ShownGame:
    """Film game 0 of ``m``'s ``games`` test games on ``seed``, played in their batch (so it
    is that game, step for step, on the machine that played them) and keep the GIF on the
    model's training run as ``eval/test_game-G{games}-S{seed}.gif``, in place of one a
    report wrote there before."""
    import tempfile
    from pathlib import Path

    _, movie, _ = evaluate_model(
        f"models:/{m.name}/{m.version}",
        games=games,
        keep=1,
        seed=seed,
        tracking_uri=uri,
        record=True,
    )
    data = gif_bytes(movie)
    name = f"test_game-G{games}-S{seed}.gif"
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / name).write_bytes(data)
        client.log_artifact(m.run_id, str(Path(tmp) / name), "eval")
    return ShownGame(
        method=m.method,
        seed=m.seed,
        version=m.version,
        won=movie.won,
        lost=movie.lost,
        gif=data,
        artifact=f"runs:/{m.run_id}/eval/{name}",
    )
