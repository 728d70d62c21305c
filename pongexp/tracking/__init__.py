"""The MLflow boundary: stores, a cell's run, checkpoints, the registry, untrusted files."""
