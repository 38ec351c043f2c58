"""The training bridge: SLAM-agnostic fine-tuning of a trained policy against an external SLAM.

Modules: ``schedule`` (alpha_t, the blend, ``BridgedSignal``), ``external``
(``AsyncExternalSlam``: shards of any SlamBackend stepped in threads, with fault handling),
``env`` (``BridgeEnv``, ``BridgeSlam``, the gtsam and toy externals), ``finetune`` (the
``aslam finetune`` command), ``config``, ``calibrate`` (the U_new scale measurement),
``ablation`` (bridge against abrupt swap: table and plot). See docs/bridge.md.
"""

from __future__ import annotations

from aslam.bridge.config import BridgeConfig, FinetuneConfig
from aslam.bridge.schedule import BridgedSignal, BridgeSchedule, blend, bridge_alpha

__all__ = ["BridgeConfig", "FinetuneConfig", "BridgeSchedule", "BridgedSignal", "blend", "bridge_alpha"]
