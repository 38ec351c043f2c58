"""Evaluation: ground-truth free-space raster, metrics, baseline agents, ``aslam eval`` and figures (docs/evaluation.md)."""
