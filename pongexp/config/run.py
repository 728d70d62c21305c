"""A run's fields: ``RunFields`` (every knob of one training run, the paper's defaults, each
field's meaning, unit and range in its metadata), ``FIELDS`` and ``ConfigError``. ``RunConfig``
(these fields with a checked ``replace``) is in ``values``, beside the checks it calls."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field, fields
from typing import Any, Literal, get_args


class ConfigError(ValueError):
    """A bad configuration value; the message is one line naming the key."""


def _doc(doc: str, unit: str = "", values: str = "") -> dict[str, Any]:
    """A field's one-line meaning, its unit and, where no check below gives it, the values it
    takes: what ``pongexp config`` and docs/configuration.md show (``pongexp.config_docs``)."""
    return {"doc": doc, "unit": unit, "values": values}


def _choice(kind: object, doc: str) -> dict[str, Any]:
    """A choice field's values: those of its ``Literal`` type ``kind``, in their order."""
    return {"choices": get_args(kind), **_doc(doc)}


# the values of each choice field as a type, so that mypy checks what is compared or passed
Algorithm = Literal["dqn", "sarsa"]
Memory = Literal["none", "lstm"]
Loss = Literal["mse", "huber"]
SarsaNextAction = Literal["epsilon_greedy", "stored"]
Device = Literal["auto", "cpu", "cuda"]
Precision = Literal["fp32", "bf16", "auto"]
Register = Literal["final", "best"]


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
MAX_ALE_INT = 2**31 - 1  # ALE takes its settings (frames per episode, no-ops) as C ints
MAX_THREADS = 1024  # torch takes a C int, then starts that many threads at its first matmul


@dataclass(frozen=True, kw_only=True)
class RunFields:
    """Every knob of one training run, each given by name; the defaults are the paper's
    settings. Each field's metadata holds its meaning, unit and range (``_doc``, ``_range``,
    ``_choice``). Unchecked: ``make_config`` builds a checked ``RunConfig``."""

    # identity of the cell
    study: str = field(
        default="paper",
        metadata=_doc(
            "the study the run belongs to: its MLflow experiment and its folder under "
            "mlartifacts/ and reports/ (a study file's [study] name)",
            values="letters, digits, _ . - (at most 100)",
        ),
    )
    algorithm: Algorithm = field(
        default="dqn",
        metadata=_choice(
            Algorithm, "the bootstrap action a′ of the TD target: argmax (DQN) or Deep SARSA's"
        ),
    )
    memory: Memory = field(
        default="none",
        metadata=_choice(Memory, "the network's core: FC-256 or LSTM-256 (replay of sequences)"),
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
            1,
            MAX_ALE_INT,
            doc="an episode is cut (truncated) after this many emulator frames",
            unit="frames",
        ),
    )
    noop_max: int = field(
        default=0,
        metadata=_range(
            0,
            MAX_ALE_INT,
            doc="up to this many no-op actions at each episode start (0: none), fewer than "
            "max_episode_frames / frame_skip",
            unit="actions",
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
    loss: Loss = field(
        default="mse", metadata=_choice(Loss, "TD loss: squared error (the paper) or Huber")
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
    sarsa_next_action: SarsaNextAction = field(
        default="epsilon_greedy",
        metadata=_choice(
            SarsaNextAction,
            "Deep SARSA's a′: ε-greedy at update time (the paper) or the action taken in s′",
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
    device: Device = field(
        default="auto",
        metadata=_choice(Device, "where torch runs (auto: CUDA if torch sees a GPU)"),
    )
    precision: Precision = field(
        default="fp32",
        metadata=_choice(
            Precision,
            "bf16 autocast or fp32; auto: bf16 where the hardware does it (AMX, "
            "AVX512-BF16, CUDA), fp32 elsewhere",
        ),
    )
    torch_threads: int = field(
        default=0,
        metadata=_range(
            0,
            MAX_THREADS,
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
    register: Register = field(
        default="final",
        metadata=_choice(
            Register, "the net registered: the final one (the paper) or the best-evaluated snapshot"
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


FIELDS = {f.name: f for f in fields(RunFields)}


def method_label(algorithm: str, memory: str) -> str:
    """A method's name (``DQN``, ``SARSA+LSTM``, ...): the tag ``pongexp.method`` of its runs
    and models, and its name in the report's tables and figures."""
    return algorithm.upper() + ("" if memory == "none" else f"+{memory.upper()}")


# every method the config allows (algorithm × memory), in the order of its choices
METHODS: list[tuple[Algorithm, Memory]] = [
    (algorithm, memory) for algorithm in get_args(Algorithm) for memory in get_args(Memory)
]
LABELS = {method: method_label(*method) for method in METHODS}
