"""The solves: the batch solve, the incremental engine (stream), and their uncertainty."""
