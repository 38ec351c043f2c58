"""Validation of the Warp SLAM against gtsam (issue 4, parts 1-2; docs/validation.md).

Modules: ``rebuild`` (a Warp window as a gtsam ``NonlinearFactorGraph``, optimized, with
``Marginals``), ``suite`` (the checks as functions returning numbers), ``fixed_lag``
(marginalize mode against gtsam's fixed-lag smoothers over a recorded sequence), ``rollout``
(one BatchSim rollout fed to several SLAM backends), ``compare`` (GtsamSlam against the Warp
SLAM: ATE and cost per step), ``report`` (``aslam validate``).
"""

from __future__ import annotations

from aslam.validate.rebuild import GtsamSolution, rebuild, solve

__all__ = ["GtsamSolution", "rebuild", "solve"]
