"""The MLflow UI's pages of a study (its training runs, its methods compared) and the view
comparing the methods, kept on the study's experiment."""

from __future__ import annotations

import json
from typing import Any

from pongexp.tracking.store import METHOD_TAG, TAG, TEST_GAMES_TAG, TEST_METRICS


def runs_page(experiment: str, ui: str) -> str:
    """The address of the training runs of experiment id ``experiment`` in the MLflow UI at
    ``ui``. MLflow 3.18's UI picks its GenAI or model-training pages by a ``workflowType`` it
    keeps in the browser (GenAI unless told), not by the experiment's kind tag; the address
    tells it."""
    return f"{ui.rstrip('/')}/#/experiments/{experiment}/runs?workflowType=machine_learning"


def _chart(key: str, kind: str = "LINE") -> dict[str, Any]:
    """A chart of metric ``key`` in the MLflow UI's view state: a line by step, or a bar of
    the latest value (``BAR``), over every run shown."""
    chart = {"uuid": f"pongexp-{key}", "type": kind, "metricKey": key, "deleted": False}
    chart |= {"metricSectionId": "pongexp", "isGenerated": False, "runsCountToCompare": 1000}
    if kind == "LINE":
        chart |= {"selectedMetricKeys": [key], "xAxisKey": "step", "useGlobalXaxisKey": False}
        chart |= {"scaleType": "linear", "xAxisScaleType": "linear", "yAxisKey": "metric"}
        chart |= {"lineSmoothness": 0, "useGlobalLineSmoothing": True, "range": {}}
    return chart


# the MLflow UI's view comparing the study's methods, kept as the experiment tag of a view the
# UI's "Share" button makes (``mlflow.sharedViewState.KEY``; its page: ``viewStateShareKey``):
# runs grouped by method (each group one method's seeds, its curves their mean), sorted by the
# test score the report writes, every run shown on the charts (the UI's default: the first 10),
# the charts the curves by agent step and the test score
METHODS_VIEW_KEY = "pongexp-methods"
METHODS_VIEW = {
    "compareRunCharts": [
        _chart("episode_reward_by_step"),
        _chart("eval_reward_mean"),
        _chart(TEST_METRICS[0], "BAR"),
        _chart("episode_length_by_step"),
        _chart("loss"),
    ],
    "compareRunSections": [
        {"uuid": "pongexp", "name": "Methods compared", "display": True, "isReordered": False}
    ],
    "orderByKey": f"metrics.`{TEST_METRICS[0]}`",
    "orderByAsc": False,
    "selectedColumns": [
        *(f"metrics.`{key}`" for key in (*TEST_METRICS, "total_steps")),
        *(f"tags.`{key}`" for key in (METHOD_TAG, f"{TAG}seed", TEST_GAMES_TAG)),
    ],
    "groupBy": {
        "aggregateFunction": "average",
        "groupByKeys": [{"mode": "tag", "groupByData": METHOD_TAG}],
    },
    "runsHiddenMode": "SHOW_ALL",
}


METHODS_VIEW_TAG = f"mlflow.sharedViewState.{METHODS_VIEW_KEY}"


def write_methods_view(client, experiment: str, *, replace: bool = True) -> None:
    """Put ``METHODS_VIEW`` onto the training runs' experiment id ``experiment`` where it is
    not there as it is now (``replace=False``: where it is not there at all, so that the
    workers of a grid, which found it written by the grid, write nothing at once). Training,
    import and the report write it; the UI only reads."""
    view = json.dumps(METHODS_VIEW)
    have = client.get_experiment(experiment).tags.get(METHODS_VIEW_TAG)
    if have != view and (replace or have is None):
        client.set_experiment_tag(experiment, METHODS_VIEW_TAG, view)


def methods_page(client, experiment: str, ui: str) -> str | None:
    """The address of the methods compared in the MLflow UI at ``ui``: the runs page of
    experiment id ``experiment`` (``runs_page``) in chart mode with ``METHODS_VIEW``; None
    where the experiment holds no view yet (runs written before it, until a report)."""
    if METHODS_VIEW_TAG not in client.get_experiment(experiment).tags:
        return None
    return f"{runs_page(experiment, ui)}&compareRunsMode=CHART&viewStateShareKey={METHODS_VIEW_KEY}"
