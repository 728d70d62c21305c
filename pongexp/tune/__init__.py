"""Tuning: Optuna studies of the learning rate and the epsilon schedule."""
