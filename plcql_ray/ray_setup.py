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

        addr = read_ray_address()
    except Exception:  # private API; absent means no `ray start` cluster
        return None
    if addr and not _reachable(addr):
        # `ray start` leaves its address behind when its processes are killed rather
        # than stopped; joining it would wait forever
        print(
            f"warning: the `ray start` cluster recorded at {addr} does not answer; "
            "starting a local instance instead",
            flush=True,
        )
        return None
    return addr


def _reachable(addr: str, timeout: float = 2.0) -> bool:
    """Whether something listens at ``host:port`` (the cluster's GCS)."""
    import socket

    host, _, port = addr.rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            return True
    except (OSError, ValueError):
        return False


def connect(address: str | None = None, *, local_cpus: int = 2) -> str:
    """Initialise Ray; returns "cluster" or "local". ``address="local"``: a new local
    instance of ``local_cpus``, whatever runs on the machine already (a second job beside
    one whose local instance Ray has recorded as the machine's cluster)."""
    import ray

    if ray.is_initialized():
        return "existing"
    if address == "local":
        addr = None
    else:
        addr = address or os.environ.get("RAY_ADDRESS") or _ray_start_cluster_address()
    if addr:
        ray.init(address=addr, log_to_driver=False)
        return "cluster"
    # address="local": without it ray.init reads the recorded `ray start` address itself
    # and, finding one (even the dead one skipped above), refuses num_cpus
    ray.init(
        address="local",
        num_cpus=max(os.cpu_count() or 2, local_cpus),
        include_dashboard=False,
        log_to_driver=False,
    )
    return "local"
