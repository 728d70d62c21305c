"""The study's registered models and their test games, cached on each model's run.

Models are found through the MLflow Model Registry alone: every version of
``pong-{algorithm}-{memory}`` tagged ``pongexp.study = STUDY``. Test rewards of a version are
kept as ``eval/test_rewards-G{games}-S{seed}.json`` on the version's run, so a second report
does not replay them unless ``replay=True``.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pongexp.agent.play import ActionStats
from pongexp.config import LABELS, METHODS, seed_of_tag


class ReportError(RuntimeError):
    """The report cannot be made (e.g. no registered models); one line."""


@dataclass(kw_only=True)
class ModelEntry:
    """One registered model version of the study, with what the report learns about it."""

    method: str
    name: str
    version: str
    run_id: str
    seed: int
    game: str  # the run's ``game`` param: the range of its scores, whether the paper compares
    run_data: Any  # the run's ``RunData`` (metrics, params, tags), read once for Table 1
    rewards: np.ndarray = field(default_factory=lambda: np.zeros(0))
    actions: ActionStats = field(default_factory=lambda: ActionStats())
    eval_seconds: float | None = None  # None: read from the cache


def find_models(client, study: str) -> list[ModelEntry]:
    """Every registered version of the study's models (``registry.find_study_models``), in
    the order of METHODS, then by seed and version, each with its run's data; a ReportError
    (one line) for a version whose seed tag is not a seed."""
    from pongexp.tracking.registry import find_study_models

    out = []
    for method, version in find_study_models(client, study, METHODS):
        tag = version.tags.get("pongexp.seed", "0")
        seed = seed_of_tag(tag)
        if seed is None:
            raise ReportError(
                f"model {version.name} version {version.version}: tag pongexp.seed "
                f"{str(tag)[:20]!r} is not a seed"
            )
        data = client.get_run(version.run_id).data
        out.append(
            ModelEntry(
                method=LABELS[method],
                name=version.name,
                version=version.version,
                run_id=version.run_id,
                seed=seed,
                game=data.params.get("game", "pong"),
                run_data=data,
            )
        )
    order = list(LABELS.values())
    out.sort(key=lambda m: (order.index(m.method), m.seed, int(m.version)))
    return out


def _read_cached(
    path: Path, games: int, game: str, label: str
) -> tuple[np.ndarray, ActionStats] | None:
    """``(rewards, action statistics)`` of a cached test-games file, an untrusted file from
    the store read with the archive's bound and checked (ReportError, one line, if it is
    damaged); None for a file that predates action statistics."""
    from pongexp.archive.read import MAX_JSON_BYTES
    from pongexp.tracking.untrusted import check_test_games, read_json

    cached = read_json(path, label, MAX_JSON_BYTES, ReportError)
    if not check_test_games(cached, games=games, game=game, label=label, error=ReportError):
        return None
    actions = ActionStats(
        np.array(cached["action_steps"], dtype=np.int64),
        np.array(cached["action_changes"], dtype=np.int64),
        np.array(cached["action_counts"], dtype=np.int64),
    )
    return np.array(cached["rewards"], dtype=float), actions


def test_rewards(
    client, m: ModelEntry, *, games: int, seed: int, uri: str, replay: bool, play: bool = True
) -> None:
    """Fill ``m.rewards`` and ``m.actions``: from the run's cached artifact, else (or when the
    cache predates action statistics) by playing ``games`` games; with ``play=False`` a model
    without them is a one-line ReportError. A damaged cache is a one-line ReportError
    (``--replay`` plays the games again and replaces it)."""
    from pongexp.report.games import evaluate_model

    art = f"eval/test_rewards-G{games}-S{seed}.json"
    if not replay:
        with tempfile.TemporaryDirectory() as tmp:
            try:
                path = client.download_artifacts(m.run_id, art, tmp)
            except Exception:  # noqa: BLE001 - not cached yet
                path = None
            if path is not None:
                label = f"{m.method} seed {m.seed} (run {m.run_id}): {art}"
                cached = _read_cached(Path(path), games, m.game, label)
                if cached is not None:
                    m.rewards, m.actions = cached
                    return
    if not play:
        raise ReportError(
            f"{m.method} seed {m.seed} (model {m.name}/{m.version}): no cached {games} test "
            f"games of seed {seed} on run {m.run_id}, and --no-play plays none"
        )
    t0 = time.perf_counter()
    rewards, _, _ = evaluate_model(
        f"models:/{m.name}/{m.version}", games=games, seed=seed, tracking_uri=uri, actions=m.actions
    )
    m.eval_seconds = time.perf_counter() - t0
    m.rewards = rewards
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / Path(art).name
        p.write_text(
            json.dumps(
                {
                    "games": games,
                    "seed": seed,
                    "model": f"{m.name}/{m.version}",
                    "rewards": rewards.tolist(),
                    "action_steps": m.actions.steps.tolist(),
                    "action_changes": m.actions.changes.tolist(),
                    "action_counts": m.actions.counts.tolist(),
                }
            )
        )
        client.log_artifact(m.run_id, str(p), "eval")
