"""Acting, replay, learning and greedy play: no MLflow, no Optuna."""
