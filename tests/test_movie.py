"""Filmed games: the emulator's colour screen of a real Pong game, the game it films, the GIF."""

import io

import numpy as np
import pytest
import torch

from pongexp.agent.env import PongVecEnv
from pongexp.agent.movie import Movie
from pongexp.agent.nets import ExportedPolicy, QNetwork
from pongexp.agent.play import play
from pongexp.config import make_config
from pongexp.report.games import describe_movie, gif_bytes

MAX_GIF_BYTES = 3_000_000  # a whole game of a trained agent, for the report and a browser


def check_game_gif(data: bytes) -> list[np.ndarray]:
    """Assert ``data`` is a GIF of the real screen: at least 210x160, in colour, with the
    score bar over the field; returns its frames (RGB)."""
    from PIL import Image, ImageSequence

    assert 0 < len(data) <= MAX_GIF_BYTES
    img = Image.open(io.BytesIO(data))
    assert img.format == "GIF" and img.width >= 160 and img.height >= 210
    frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(img)]
    screen = np.stack(frames)[:, :, :160].astype(int)  # the emulator's part, left
    r, g, b = screen[..., 0], screen[..., 1], screen[..., 2]
    assert ((r != g) | (g != b)).mean() > 0.5  # colour: Pong's field is brown, not grey
    # the score bar (rows 0-23): both players' digits, orange and green, on the field's brown
    bar = screen[:, 1:24].reshape(-1, 3)
    colours = {tuple(c) for c in np.unique(bar, axis=0)}
    assert any(c[1] > c[0] for c in colours), colours  # the agent's green digits
    assert any(c[0] > 200 and c[1] > 100 for c in colours), colours  # the opponent's orange
    return frames


def test_a_movie_keeps_evenly_spaced_steps_and_the_last():
    movie = Movie(step_ms=1000 / 15, max_frames=8)
    for step in range(37):  # the start and 36 steps: 37 pictures
        movie.add(np.full((4, 4, 3), step, np.uint8), np.full((2, 2), step, np.uint8), 1)
    movie.finish()
    kept = [int(s[0, 0, 0]) for s in movie.screens]
    assert movie.every == 8 and kept == [0, 8, 16, 24, 32, 36]  # 36: the last, the final score
    assert [int(v[0, 0]) for v in movie.views] == kept
    assert movie.won == 37 and movie.frame_ms == pytest.approx(8000 / 15)


@pytest.mark.slow
def test_a_filmed_pong_game_is_game_0_and_a_small_colour_gif():
    # an untrained net on real Pong, games cut at 1,200 frames (300 agent steps)
    torch.manual_seed(0)
    policy = ExportedPolicy(QNetwork((4, 80, 64), 6, "none")).eval()
    cfg = make_config({"max_episode_frames": 1200})
    rewards, movie = play(policy, PongVecEnv(cfg, 2), games=2, seed=5, record=True)
    again, none = play(policy, PongVecEnv(cfg, 2), games=2, seed=5)
    assert none is None and np.array_equal(rewards, again)  # filming changes no game
    assert movie.reward == rewards[0] and movie.lost > 0  # game 0, its points counted
    assert movie.steps == 301 and len(movie.screens) == 301 and movie.every == 1
    assert movie.screens[0].shape == (210, 160, 3) and movie.views[0].shape == (80, 64)
    assert f"{movie.won}-{movie.lost} ({movie.reward:+d}), 300 agent steps" in describe_movie(movie)
    data = gif_bytes(movie)
    frames = check_game_gif(data)
    assert len(data) < 300_000 and len(frames) > 200  # ~0.3 kB a frame: identical ones merge
    # beside the screen, the agent's view: its gray field at the screen's field rows
    view = frames[0][34:194, 168:].astype(int)
    assert view.shape == (160, 128, 3) and (view[..., 0] == view[..., 1]).all()
