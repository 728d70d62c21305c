"""The MLflow boundary: stores, a cell's run, checkpoints, the registry, loading policies, untrusted
files."""
