"""Each model's test score written onto its training run and its registered model version, so
that the MLflow UI sorts and compares the study's runs by it.

On the run: metrics ``test_reward_mean`` and ``test_reward_iqm`` (step 0) and tags
``pongexp.test_games`` and ``pongexp.test_seed``; on the model version: the same four as tags.
What the store already holds is read first: a report over the same games writes nothing, one
over other games (another ``--games`` or test seed) overwrites the tags and logs the new
values, the latest being the one the UI shows.
"""

from __future__ import annotations

import time

from pongexp import stats
from pongexp.report.models import ModelEntry
from pongexp.tracking.store import TAG, TEST_GAMES_TAG, TEST_METRICS, TEST_SEED_TAG


def _latest(client, run_id: str, key: str) -> float | None:
    """The value the run shows for metric ``key`` (MLflow's latest: highest step, then
    newest), None if it has none."""
    history = client.get_metric_history(run_id, key)
    if not history:
        return None
    return max(history, key=lambda m: (m.step, m.timestamp)).value


def write_scores(client, models: list[ModelEntry], *, games: int, seed: int) -> str:
    """Write each model's test score (its ``rewards``, played on test seed ``seed``) onto its
    run and model version where the store does not hold it yet; returns one line saying
    what was written."""
    from mlflow.entities import Metric, RunTag

    wanted_tags = {TEST_GAMES_TAG: str(games), TEST_SEED_TAG: str(seed)}
    new = replaced = 0
    before: set[str] = set()
    for m in models:
        values = dict(
            zip(TEST_METRICS, (float(m.rewards.mean()), stats.iqm(m.rewards)), strict=True)
        )
        run_tags = client.get_run(m.run_id).data.tags
        held = {k: run_tags.get(k) for k in wanted_tags}
        now = int(time.time() * 1000)
        metrics = [
            Metric(k, v, now, 0) for k, v in values.items() if _latest(client, m.run_id, k) != v
        ]
        tags = [RunTag(k, v) for k, v in wanted_tags.items() if held[k] != v]
        version = client.get_model_version(m.name, m.version)
        on_version = {**wanted_tags, **{f"{TAG}{k}": repr(v) for k, v in values.items()}}
        version_tags = {k: v for k, v in on_version.items() if version.tags.get(k) != v}
        if not (metrics or tags or version_tags):
            continue
        if metrics or tags:
            client.log_batch(m.run_id, metrics=metrics, tags=tags)
        for k, v in version_tags.items():
            client.set_model_version_tag(m.name, m.version, k, v)
        if held[TEST_GAMES_TAG] is None:
            new += 1
        else:
            replaced += 1
            before.add(f"{held[TEST_GAMES_TAG]} games on test seed {held[TEST_SEED_TAG]}")
    what = f"{games} games on test seed {seed}"
    if not (new or replaced):
        return f"test scores ({what}): already on the {len(models)} runs and model versions"
    line = f"test scores ({what}) written onto {new + replaced} runs and their model versions"
    if replaced:
        line += (
            f"; {replaced} of them held {', '.join(sorted(before))}: tags overwritten, "
            "the new values logged as the latest"
        )
    return line
