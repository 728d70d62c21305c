"""Run and study configuration: frozen dataclasses, TOML loading, validation.

A study file (TOML) has three tables:

    [study]  name = "paper"            # the MLflow experiment name
    [run]    lr = 1e-4 ...             # base RunConfig values (paper defaults otherwise)
    [grid]   algorithm = ["dqn", ...]  # axes: any RunConfig field given as a list

Every error is a ``ConfigError`` whose message is one line naming the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import re
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A bad configuration value; the message is one line naming the key."""


def _doc(doc: str, unit: str = "", values: str = "") -> dict[str, Any]:
    """A field's one-line meaning, its unit and, where no check below gives it, the values it
    takes: what ``pongexp config`` and docs/configuration.md show (``pongexp.config_docs``)."""
    return {"doc": doc, "unit": unit, "values": values}


def _choice(*options: str, doc: str = "") -> dict[str, Any]:
    return {"choices": options, **_doc(doc)}


def _range(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    doc: str = "",
    unit: str = "",
) -> dict[str, Any]:
    return {"lo": lo, "hi": hi, "lo_open": lo_open, **_doc(doc, unit)}


MAX_SEED = 20_000  # ALE seeds are int32: the trainer seeds game i with seed * 100_003 + ...
MAX_REPLAY = 50_000_000  # ~256 GB of frames at 80x64


@dataclass(frozen=True)
class RunConfig:
    """Every knob of one training run; the defaults are the paper's settings. Each field's
    metadata holds its meaning, unit and range (``_doc``, ``_range``, ``_choice``)."""

    # identity of the cell
    study: str = field(
        default="paper",
        metadata=_doc(
            "the study the run belongs to: its MLflow experiment and its folder under "
            "mlartifacts/ and reports/ (a study file's [study] name)",
            values="letters, digits, _ . - (at most 100)",
        ),
    )
    algorithm: str = field(
        default="dqn",
        metadata=_choice(
            "dqn",
            "sarsa",
            doc="the bootstrap action a′ of the TD target: argmax (DQN) or Deep SARSA's",
        ),
    )
    memory: str = field(
        default="none",
        metadata=_choice(
            "none", "lstm", doc="the network's core: FC-256 or LSTM-256 (replay of sequences)"
        ),
    )
    seed: int = field(
        default=0,
        metadata=_range(
            0, MAX_SEED, doc="seeds the games, the networks, ε-greedy and replay sampling"
        ),
    )

    # environment (ALE v5 protocol by default)
    game: str = field(
        default="pong", metadata=_doc("the Atari game", values="an ALE ROM id (pong, breakout)")
    )
    num_envs: int = field(
        default=1,
        metadata=_range(1, 256, doc="games stepped together in one vector env", unit="games"),
    )
    frame_skip: int = field(
        default=4,
        metadata=_range(
            1, 16, doc="emulator frames per agent step (the action repeats)", unit="frames"
        ),
    )
    repeat_action_probability: float = field(
        default=0.25,
        metadata=_range(
            0.0,
            1.0,
            doc="sticky actions: chance that the emulator repeats the previous action instead",
            unit="probability",
        ),
    )
    max_episode_frames: int = field(
        default=108_000,
        metadata=_range(
            1, doc="an episode is cut (truncated) after this many emulator frames", unit="frames"
        ),
    )
    noop_max: int = field(
        default=0,
        metadata=_range(
            0, doc="up to this many no-op actions at each episode start (0: none)", unit="actions"
        ),
    )
    frame_stack: int = field(
        default=4,
        metadata=_range(1, 16, doc="frames stacked into one observation", unit="frames"),
    )

    # budget: stop at whichever comes first
    episodes: int = field(
        default=400,
        metadata=_range(
            0,
            doc="stop after this many episodes, all games together (0: no limit)",
            unit="episodes",
        ),
    )
    total_steps: int = field(
        default=0,
        metadata=_range(
            0,
            doc="stop after this many agent steps, all games together (0: no limit)",
            unit="agent steps",
        ),
    )
    stop_reward: float = field(
        default=math.inf,
        metadata=_doc(
            "stop once the mean reward of the last stop_window episodes reaches this",
            unit="points (agent − opponent)",
            values="a number (inf: no target)",
        ),
    )
    stop_window: int = field(
        default=20,
        metadata=_range(1, doc="episodes averaged for stop_reward", unit="episodes"),
    )

    # learning
    gamma: float = field(
        default=0.99, metadata=_range(0.0, 1.0, doc="discount per agent step", unit="factor")
    )
    n_step: int = field(
        default=1,
        metadata=_range(
            1,
            20,
            doc="rewards summed into a target before it bootstraps (1: the paper's one-step)",
            unit="agent steps",
        ),
    )
    lr: float = field(
        default=1e-4, metadata=_range(0.0, 1.0, lo_open=True, doc="Adam's learning rate")
    )
    loss: str = field(
        default="mse",
        metadata=_choice("mse", "huber", doc="TD loss: squared error (the paper) or Huber"),
    )
    batch_size: int = field(
        default=128,
        metadata=_range(
            1,
            doc="loss-bearing steps per update (LSTM: batch_size // seq_len sequences)",
            unit="transitions",
        ),
    )
    replay_size: int = field(
        default=10_000,
        metadata=_range(
            16,
            MAX_REPLAY,
            doc="replay capacity over all games (replay_size // num_envs each), one frame each",
            unit="entries",
        ),
    )
    learning_starts: int = field(
        default=128,
        metadata=_range(0, doc="agent steps before the first update", unit="agent steps"),
    )
    train_every: int = field(
        default=1,
        metadata=_range(
            1,
            doc="agent steps (all games) per update: 8 games, train_every 4 = 2 updates a step",
            unit="agent steps",
        ),
    )
    target_update: int = field(
        default=0,
        metadata=_range(
            0,
            doc="agent steps between target-net syncs (0: at each episode start, the paper)",
            unit="agent steps",
        ),
    )
    sarsa_next_action: str = field(
        default="epsilon_greedy",
        metadata=_choice(
            "epsilon_greedy",
            "stored",
            doc="Deep SARSA's a′: ε-greedy at update time (the paper) or the action taken in s′",
        ),
    )
    grad_clip: float = field(
        default=0.0,
        metadata=_range(0.0, doc="clip the gradient's L2 norm to this (0: no clipping)"),
    )

    # exploration: linear schedule over agent steps
    eps_start: float = field(
        default=1.0, metadata=_range(0.0, 1.0, doc="ε at the first step", unit="probability")
    )
    eps_end: float = field(
        default=0.02,
        metadata=_range(
            0.0, 1.0, doc="ε from the end of the decay on (at most eps_start)", unit="probability"
        ),
    )
    eps_decay_steps: int = field(
        default=200_000,
        metadata=_range(
            1, doc="agent steps over which ε falls linearly to eps_end", unit="agent steps"
        ),
    )

    # recurrent replay (memory = "lstm")
    seq_len: int = field(
        default=8,
        metadata=_range(1, doc="loss-bearing steps of a replayed sequence", unit="agent steps"),
    )
    burn_in: int = field(
        default=4,
        metadata=_range(
            0,
            doc="steps unrolled before them from the stored LSTM state, without loss",
            unit="agent steps",
        ),
    )

    # compute
    device: str = field(
        default="auto",
        metadata=_choice(
            "auto", "cpu", "cuda", doc="where torch runs (auto: CUDA if torch sees a GPU)"
        ),
    )
    precision: str = field(
        default="fp32",
        metadata=_choice(
            "fp32",
            "bf16",
            "auto",
            doc="bf16 autocast or fp32; auto: bf16 where the hardware does it (AMX, "
            "AVX512-BF16, CUDA), fp32 elsewhere",
        ),
    )
    torch_threads: int = field(
        default=0,
        metadata=_range(
            0,
            doc="torch threads (0: torch's default; a grid's worker: cores / workers)",
            unit="threads",
        ),
    )
    compile: bool = field(
        default=False,
        metadata=_doc("torch.compile the update's forward passes (docs/measurements.md)"),
    )

    # bookkeeping
    checkpoint_every: int = field(
        default=10,
        metadata=_range(
            1, doc="checkpoint, and write the metrics to MLflow, every this many", unit="episodes"
        ),
    )
    checkpoint_minutes: float = field(
        default=10.0,
        metadata=_range(
            0.0,
            doc="also checkpoint at the first episode end this long after the last (0: off)",
            unit="minutes",
        ),
    )
    log_every: int = field(
        default=1000,
        metadata=_range(
            1, doc="step metrics (loss, q_mean, epsilon, ...) every this many", unit="agent steps"
        ),
    )
    register_model: bool = field(
        default=True,
        metadata=_doc("register the run's net in the Model Registry (tuning trials: false)"),
    )

    # evaluation during training
    eval_every: int = field(
        default=0,
        metadata=_range(
            0,
            doc="play eval_games greedy games on an env of its own every this many, and at the "
            "end (0: never)",
            unit="agent steps",
        ),
    )
    eval_games: int = field(
        default=8,
        metadata=_range(1, 1000, doc="greedy games per evaluation during training", unit="games"),
    )
    register: str = field(
        default="final",
        metadata=_choice(
            "final",
            "best",
            doc="the net registered: the final one (the paper) or the best-evaluated snapshot",
        ),
    )

    # --- derived -------------------------------------------------------------------------
    @property
    def run_name(self) -> str:
        """MLflow run name, ``{algorithm}-{memory}-s{seed}``."""
        return f"{self.algorithm}-{self.memory}-s{self.seed}"

    @property
    def config_hash(self) -> str:
        """Stable hash of every field that changes what is learned (not bookkeeping)."""
        skip = {"device", "torch_threads", "compile", "checkpoint_every", "checkpoint_minutes"}
        skip |= {"log_every"}
        skip |= {"register_model"}
        skip |= {"eval_every", "eval_games"}  # evaluation plays its own games
        d = {k: v for k, v in dataclasses.asdict(self).items() if k not in skip}
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]

    @property
    def cell_key(self) -> str:
        """Stable key of the cell: run name plus config hash."""
        return f"{self.run_name}-{self.config_hash}"

    @property
    def registered_model_name(self) -> str:
        """Name of the model in the MLflow registry, ``pong-{algorithm}-{memory}``."""
        return f"pong-{self.algorithm}-{self.memory}"

    def to_params(self) -> dict[str, str]:
        """Every field as an MLflow param."""
        return {k: str(v) for k, v in dataclasses.asdict(self).items()}

    def replace(self, **changes: Any) -> RunConfig:
        """A validated copy with ``changes`` applied, of the same class (a tuning trial's
        config stays one, keeping its own cell keys)."""
        checked = make_config({**dataclasses.asdict(self), **changes})
        return dataclasses.replace(self, **dataclasses.asdict(checked))


FIELDS = {f.name: f for f in fields(RunConfig)}


def _check_value(key: str, value: Any) -> Any:
    f = FIELDS[key]
    want = type(f.default)
    if want is float and isinstance(value, int) and not isinstance(value, bool):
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
        text, want = params[key], type(FIELDS[key].default)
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


@dataclass(frozen=True)
class StudyConfig:
    """A study: a name, the base run values and the grid axes."""

    name: str
    base: dict[str, Any]
    axes: dict[str, list[Any]]
    tune: dict[str, Any] = field(default_factory=dict)
    path: str = ""

    def cells(self, overrides: dict[str, Any] | None = None) -> list[RunConfig]:
        """Every cell of the grid (the cartesian product of the axes), validated.

        ``overrides`` fix a field for every cell; a fixed axis collapses to that value.
        """
        overrides = overrides or {}
        axes = {k: v for k, v in self.axes.items() if k not in overrides}
        keys = list(axes)
        out = []
        for combo in itertools.product(*(axes[k] for k in keys)):
            values = {**self.base, **dict(zip(keys, combo, strict=True)), **overrides}
            out.append(make_config({**values, "study": self.name}))
        return out

    def run_config(self, overrides: dict[str, Any] | None = None) -> RunConfig:
        """One run: the base values, the first value of each axis, then ``overrides``."""
        first = {k: v[0] for k, v in self.axes.items()}
        return make_config({**self.base, **first, **(overrides or {}), "study": self.name})


MAX_CELLS = 10_000  # a grid larger than this is a typo, not a study


def load_study(path: str | Path) -> StudyConfig:
    """Load and validate a study TOML file."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"study file {str(p)!r} is a folder, not a TOML file")
    if not p.is_file():
        raise ConfigError(f"study file {str(p)!r} not found")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"study file {str(p)!r} is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"study file {str(p)!r} is not valid TOML: {e}") from None
    except OSError as e:
        raise ConfigError(f"study file {str(p)!r} cannot be read: {e.strerror}") from None
    if not data:
        raise ConfigError(f"study file {str(p)!r} is empty (see studies/demo.toml)")
    unknown = set(data) - {"study", "run", "grid", "tune"}
    if unknown:
        raise ConfigError(f"study file {str(p)!r}: unknown table {sorted(unknown)[0]!r}")
    for table in ("study", "run", "grid", "tune"):
        if not isinstance(data.get(table, {}), dict):
            raise ConfigError(f"{table}: expected a table [{table}], got {data[table]!r}")
    unknown = set(data.get("study", {})) - {"name"}
    if unknown:
        raise ConfigError(f"study: unknown key {sorted(unknown)[0]!r} (a [study] table has name)")
    name = data.get("study", {}).get("name", p.stem)
    if not isinstance(name, str) or not name:
        raise ConfigError("study.name: expected a non-empty string")
    check_study_name(name)
    base = dict(data.get("run", {}))
    if "study" in base:
        raise ConfigError("run.study: a run's study is the file's [study] name")
    axes: dict[str, list[Any]] = {}
    for key, values in data.get("grid", {}).items():
        if key not in FIELDS:
            raise ConfigError(f"grid: unknown config key {key!r}")
        if key in base:
            raise ConfigError(f"grid.{key}: also set in [run]; give it in one of them")
        if not isinstance(values, list):
            values = [values]
        if not values:
            raise ConfigError(f"grid.{key}: empty axis")
        for i, value in enumerate(values):
            if any(value == v and type(value) is type(v) for v in values[:i]):
                raise ConfigError(f"grid.{key}: {value!r} is repeated (a cell is run once)")
        axes[key] = values
    cells = math.prod(len(v) for v in axes.values())
    if cells > MAX_CELLS:
        raise ConfigError(f"grid: {cells:,} cells; a study has at most {MAX_CELLS:,}")
    study = StudyConfig(name, base, axes, dict(data.get("tune", {})), str(p))
    make_config({**base, "study": name})  # base values alone must be valid
    seen: set[str] = set()
    for cell in study.cells():  # every cell must be valid, and come once
        if cell.cell_key in seen:
            raise ConfigError(f"grid: cell {cell.run_name} comes twice; a cell is run once")
        seen.add(cell.cell_key)
    return study
