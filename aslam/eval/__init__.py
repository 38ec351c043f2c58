"""Evaluation: ground-truth free-space raster, ``aslam eval`` and figures (docs/evaluation.md); the agents
are ``aslam.agents``, the metrics ``aslam.metrics``."""
