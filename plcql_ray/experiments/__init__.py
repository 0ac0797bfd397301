"""Experiments: grids of (task, quality, variant, seed) trials on Ray Tune, and reports."""
