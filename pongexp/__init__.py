"""pongexp: the paper's four methods on Atari Pong as a repeatable MLflow + Optuna experiment."""

__version__ = "0.1.0"
