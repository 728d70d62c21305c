"""The training state a resume needs, as one dataclass; a checkpoint is its ``to_dict``.

The checkpoint schema (``tracking.checkpoint``) follows from these fields: every field is a
part of the file, ``Counters`` and ``RngStates`` name the keys of theirs. A checkpoint holds
only tensors, numbers, strings, lists and dicts, so ``torch.load(weights_only=True)`` reads it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any


@dataclass
class Counters:
    """Where the run is: agent steps, episodes, updates, wall seconds across resumes, the
    fraction of an update owed (``train_every``) and the agent step of the next target sync."""

    steps: int = 0
    episodes: int = 0
    updates: int = 0
    wall_seconds: float = 0.0
    update_credit: float = 0.0
    next_sync: int = 0


@dataclass
class RngStates:
    """The random streams: acting's numpy generator (JSON), torch's global one and the
    learner's (SARSA's ε-greedy bootstrap)."""

    numpy: str
    torch: Any
    learner: Any


@dataclass
class TrainingState:
    """Nets, optimiser, counters, random streams, replay, the episodes' rewards, the
    best-evaluated snapshot (``register = "best"``; empty otherwise) and the evaluations."""

    net: dict[str, Any]
    target: dict[str, Any]
    opt: dict[str, Any]
    counters: Counters
    rng: RngStates
    replay: dict[str, Any]
    rewards: list[float]
    best: dict[str, Any] = field(default_factory=dict)
    evals: list[list[float]] = field(default_factory=list)  # [agent step, eval mean] pairs

    def to_dict(self) -> dict[str, Any]:
        """The state as a checkpoint holds it: the dataclasses become dicts (tensors are
        neither copied nor converted)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["counters"] = _as_dict(self.counters)
        out["rng"] = _as_dict(self.rng)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainingState:
        """The state of a checkpoint's parts (checked by ``tracking.checkpoint``); parts a
        version-1 checkpoint may lack (``best``, ``evals``) start empty."""
        parts = {f.name: data[f.name] for f in fields(cls) if f.name in data}
        parts["counters"] = Counters(**{k: data["counters"][k] for k in part_keys(Counters)})
        parts["rng"] = RngStates(**{k: data["rng"][k] for k in part_keys(RngStates)})
        parts["best"] = dict(data.get("best") or {})
        parts["evals"] = [list(e) for e in data.get("evals") or []]
        return cls(**parts)


def part_keys(part: type) -> tuple[str, ...]:
    """The keys of a part of the state that is a dataclass (``Counters``, ``RngStates``)."""
    return tuple(f.name for f in fields(part))


def _as_dict(part: Any) -> dict[str, Any]:
    return {f.name: getattr(part, f.name) for f in fields(part)}
