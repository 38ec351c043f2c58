"""Evaluation: ground-truth free-space raster, ``aslam eval`` and figures (docs/evaluation.md), ``aslam play``
(one checkpoint's rollout and figure), the SLAM covariance-consistency protocol (``consistency``, run by
``aslam bench --what accuracy``; docs/validation.md) and the results page (``aslam results``); the agents are
``aslam.agents``, the metrics ``aslam.metrics``."""
