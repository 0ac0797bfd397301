"""Connecting to Ray the way users expect from a command-line job.

- ``--address`` or ``RAY_ADDRESS`` (set by ``ray job submit``): connect there.
- a cluster started with ``ray start`` on this machine: connect to it.
- otherwise: start a local instance sized for the job (logical CPUs may exceed the
  physical cores: learners, Ray Data tasks and evaluation workers each need a slot).

Never ``address="auto"`` blindly: that also finds another process's private local
instance and would share (and then lose) its resources.
"""

from __future__ import annotations

import os


def _ray_start_cluster_address() -> str | None:
    try:
        from ray._private.utils import read_ray_address

        return read_ray_address()
    except Exception:  # private API; absent means no `ray start` cluster
        return None


def connect(address: str | None = None, *, local_cpus: int = 2) -> str:
    """Initialise Ray; returns "cluster" or "local"."""
    import ray

    if ray.is_initialized():
        return "existing"
    addr = address or os.environ.get("RAY_ADDRESS") or _ray_start_cluster_address()
    if addr:
        ray.init(address=addr, log_to_driver=False)
        return "cluster"
    ray.init(num_cpus=max(os.cpu_count() or 2, local_cpus), include_dashboard=False,
             log_to_driver=False)
    return "local"
