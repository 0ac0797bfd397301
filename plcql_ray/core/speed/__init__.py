"""Everything that makes the update fast without changing its math, behind one narrow
interface (``FastPath``): the chunked counterfactual penalty on a shared critic state
block, the closed-form PPO gradients of the PAR step, SPaCQL's shared-state target, the
bf16 and ``torch.compile`` choices that fit the machine (``choice``) and the allocator
setting. ``core.algorithm`` is the plain path and the specification; the tests run the
two against each other.
"""

from plcql_ray.core.speed.choice import (
    Hardware,
    SpeedChoice,
    choose,
    probe_hardware,
    retain_freed_memory,
    separate_compile_cache,
)
from plcql_ray.core.speed.path import FastPath

__all__ = [
    "FastPath",
    "Hardware",
    "SpeedChoice",
    "choose",
    "probe_hardware",
    "retain_freed_memory",
    "separate_compile_cache",
]
