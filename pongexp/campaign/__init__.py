"""Grids on a crash-safe queue: the queue, the workers, the grid."""
