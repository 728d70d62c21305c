"""Checking config values: each field's type and range, the study name, the values that
cannot run together; ``RunConfig`` (``RunFields`` with a checked ``replace``),
``make_config``, ``config_from_params`` and ``parse_override``."""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import tomllib
from dataclasses import dataclass
from typing import Any, Self

from pongexp.config.run import FIELDS, MAX_SEED, ConfigError, RunFields


def is_int(x: Any) -> bool:
    """Whether ``x`` is an int and not a bool (``True`` is an int to Python, never to a file)."""
    return isinstance(x, int) and not isinstance(x, bool)


def is_count(x: Any) -> bool:
    """Whether ``x`` is a non-negative int (not a bool)."""
    return is_int(x) and x >= 0


def is_real(x: Any) -> bool:
    """Whether ``x`` is a finite int or float that a float can hold (not a bool, NaN, an
    infinity, or an int beyond a float's range, which ``float(x)`` would refuse)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return False
    if isinstance(x, int):
        return -sys.float_info.max <= x <= sys.float_info.max
    return math.isfinite(x)


def seed_of_tag(text: Any) -> int | None:
    """The seed a ``pongexp.seed`` tag holds (as ``str(seed)`` wrote it: decimal digits, at most
    MAX_SEED), else None: tags come from stores and archives anyone can edit."""
    if not (isinstance(text, str) and text.isascii() and text.isdigit() and len(text) <= 9):
        return None
    seed = int(text)
    return seed if seed <= MAX_SEED else None


def _check_value(key: str, value: Any) -> Any:
    f = FIELDS[key]
    want = type(f.default)
    if want is float and is_int(value):
        value = float(value)
    if want is bool and not isinstance(value, bool):
        raise ConfigError(f"{key}: expected true or false, got {value!r}")
    if want is not bool and (isinstance(value, bool) or not isinstance(value, want)):
        raise ConfigError(f"{key}: expected {want.__name__}, got {value!r}")
    if want is float and not math.isfinite(value) and not (key == "stop_reward" and value > 0):
        raise ConfigError(f"{key}: {value!r} is not a finite number")
    meta = f.metadata
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"{key}: {value!r} is not one of {', '.join(meta['choices'])}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
        bound = f"> {lo}" if meta.get("lo_open") else f">= {lo}"
        raise ConfigError(f"{key}: {value!r} is out of range (must be {bound})")
    if hi is not None and value > hi:
        raise ConfigError(f"{key}: {value!r} is out of range (must be <= {hi})")
    return value


STUDY_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")


def check_study_name(name: Any) -> str:
    """A study name becomes an experiment, a folder under mlartifacts/ and reports/: letters,
    digits, ``_ . -`` only, starting with a letter or digit (so no ``..``, ``/`` or quote)."""
    if not isinstance(name, str) or not STUDY_NAME.fullmatch(name) or ".." in name:
        raise ConfigError(
            f"study.name: {name!r} is not a plain name (letters, digits, _ . -; at most 100; "
            "it becomes a folder)"
        )
    return name


def _check_runnable(cfg: RunConfig) -> None:
    """Values each field accepts alone but that cannot run."""
    if cfg.replay_size < cfg.batch_size:
        raise ConfigError(
            f"replay_size: {cfg.replay_size} is below batch_size {cfg.batch_size} "
            "(no batch could ever be drawn)"
        )
    try:
        from ale_py.roms import get_all_rom_ids
    except ImportError:  # pragma: no cover - ale-py is a dependency
        return
    if cfg.game not in get_all_rom_ids():
        raise ConfigError(f"game: {cfg.game!r} is not an ALE game (e.g. pong, breakout)")


@dataclass(frozen=True)
class RunConfig(RunFields):
    """A run's configuration: its fields (``RunFields``) and ``replace``, which checks the
    copy as ``make_config`` checks a new one."""

    def replace(self, **changes: Any) -> Self:
        """A checked copy with ``changes`` applied, of the same class (a tuning trial's config
        stays one, keeping its own cell keys)."""
        checked = make_config({**dataclasses.asdict(self), **changes})
        return dataclasses.replace(self, **dataclasses.asdict(checked))


def make_config(values: dict[str, Any]) -> RunConfig:
    """Build a validated RunConfig from a dict; unknown keys and bad values raise ConfigError."""
    clean = {}
    for key, value in values.items():
        if key not in FIELDS:
            raise ConfigError(f"unknown config key {key!r}")
        clean[key] = _check_value(key, value)
    cfg = RunConfig(**clean)
    check_study_name(cfg.study)
    _check_runnable(cfg)
    if cfg.noop_max * cfg.frame_skip >= cfg.max_episode_frames:
        raise ConfigError(
            f"noop_max: {cfg.noop_max} no-ops of {cfg.frame_skip} frames fill an episode of "
            f"max_episode_frames {cfg.max_episode_frames} (the agent would never act)"
        )
    if cfg.eps_end > cfg.eps_start:
        raise ConfigError(f"eps_end: {cfg.eps_end} is above eps_start {cfg.eps_start}")
    if cfg.register == "best" and not cfg.eval_every:
        raise ConfigError("register: 'best' needs evaluations during training (eval_every > 0)")
    if cfg.episodes == 0 and cfg.total_steps == 0:
        raise ConfigError("episodes: set episodes or total_steps (both are 0, no budget)")
    if cfg.memory == "lstm" and (
        cfg.burn_in + cfg.seq_len + cfg.n_step > cfg.replay_size // cfg.num_envs
    ):
        raise ConfigError("seq_len: burn_in + seq_len + n_step exceed replay_size per game")
    return cfg


def config_from_params(params: dict[str, str], keys: tuple[str, ...]) -> RunConfig:
    """The RunConfig of a run's logged params (strings, untrusted), taking only ``keys`` (the
    rest at their defaults), each read back by its field's type and validated."""
    values: dict[str, Any] = {}
    for key in keys:
        if key not in params:
            continue
        text = params[key]
        want: type[Any] = type(FIELDS[key].default)  # every field has a default
        try:
            if want is bool:
                if text not in ("True", "False"):
                    raise ValueError(text)
                values[key] = text == "True"
            else:
                values[key] = want(text)
        except ValueError:
            bad = f"{key}: logged value {text[:40]!r} is not a {want.__name__}"
            raise ConfigError(bad) from None
    return make_config(values)


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``key=value`` from the command line; the value is read as TOML, else as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, raw = (s.strip() for s in text.split("=", 1))
    if key not in FIELDS:
        raise ConfigError(f"unknown config key {key!r}")
    if key == "study":
        raise ConfigError(
            "--set study: a run's study is its file's [study] name (copy the file to name another)"
        )
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value
