"""Fixtures for the RLlib tests: a local Ray sized for two learners."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def ray_local():
    """Local Ray on this 2-core machine with 4 logical CPUs: two learner actors plus the
    data and evaluation tasks (each asks for a fraction of a CPU)."""
    import ray

    if ray.is_initialized():
        ray.shutdown()
    ray.init(
        address="local",
        num_cpus=4,
        include_dashboard=False,
        log_to_driver=False,
        configure_logging=False,
    )
    from ray.data import DataContext

    ctx = DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.print_on_execution_start = False
    yield ray
    ray.shutdown()
