"""Grids on a crash-safe queue: its storage, the queue, worker liveness, the workers, the grid."""
