"""Run-level defaults shared by the entry points (``train``, ``tune``).

The algorithm's own defaults are ``plcql_ray.core.config.CoreConfig`` (mirrored in
``tune_configs/defaults.yaml``); this module holds what the *jobs* add on top.
"""

from __future__ import annotations

from typing import Any

# Speed settings of every job: resolved for the machine at start-up (bf16 penalty matmuls
# only where the device has native bf16 and they measured faster; compiled only where
# that measured faster). Same math; see plcql_ray/core/speed.py.
SPEED_TRAINING: dict[str, Any] = {"compile": "auto", "penalty_precision": "auto"}
