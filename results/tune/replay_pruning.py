"""Replay the pruning decisions of the tuning study under the fixed median rule.

    .venv/bin/python results/tune/replay_pruning.py results/tune/optuna.journal

For every pruned trial: the complete trials that had reported the very agent step it was
pruned at (what Optuna compared it with before 2026-12-15, when evaluations were reported at
the agent step they ran at), and where the fixed rule (steps aligned to the evaluation
schedule, the median of at least 4 complete trials at that step, from 150k on) stops it.
"""

import sys

import numpy as np
import optuna
from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend

EVAL_EVERY, WARMUP, MIN_TRIALS = 50_000, 150_000, 4


def aligned(trial) -> dict[int, float]:
    return {k - k % EVAL_EVERY: v for k, v in trial.intermediate_values.items()}


def main(journal: str) -> None:
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = JournalStorage(JournalFileBackend(journal))
    trials = optuna.load_study(study_name="tune:tune:dqn-none", storage=storage).trials
    for t in trials:
        if t.state.name != "PRUNED":
            continue
        done = [
            c
            for c in trials
            if c.state.name == "COMPLETE" and c.datetime_complete < t.datetime_complete
        ]
        last = max(t.intermediate_values)
        same = [c.number for c in done if last in c.intermediate_values]
        verdict = "not pruned within the steps it ran"
        for step, value in sorted(aligned(t).items()):
            others = [aligned(c)[step] for c in done if step in aligned(c)]
            if step >= WARMUP and len(others) >= MIN_TRIALS and value < np.median(others):
                verdict = (
                    f"pruned at {step:,} ({value:+.2f} < median {np.median(others):+.2f} "
                    f"of {len(others)})"
                )
                break
        print(
            f"trial {t.number}: pruned at step {last:,} against complete trial(s) {same}; "
            f"fixed rule: {verdict}"
        )


if __name__ == "__main__":
    main(sys.argv[1])
