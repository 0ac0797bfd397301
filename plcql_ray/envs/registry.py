"""Task registry.

A *task* is a real environment from a package (mpe2, gymnasium-robotics, ...) plus
everything the offline pipeline needs to know about it: which agents learn, their
observation/action sizes, the global state, the episode length, and the reference
returns that turn episode returns into normalised scores.

Task ids look like ``mpe/spread``; parametrised variants add a suffix, e.g.
``mpe/spread-n6`` for six agents. ``get_task`` is the only constructor callers use.
"""

from __future__ import annotations

from typing import Any

from plcql_ray.envs.task import (
    BUILT,
    FAMILIES,
    UNAVAILABLE,
    Task,
    UnknownTaskError,
)


def task_training_defaults(task_id: str) -> dict[str, Any]:
    """``Task.training_defaults`` of a registered task; unscaled env state otherwise
    (converted external data keeps what it stored)."""
    try:
        return get_task(task_id).training_defaults()
    except UnknownTaskError:
        return {"reward_scale": 1.0, "state_source": "env"}


def describe_tasks() -> list[str]:
    """Every family's example id, the unavailable ones with how to install them."""
    _ensure_builtin()
    out = []
    for _, example, _ in FAMILIES:
        why = UNAVAILABLE[example]() if example in UNAVAILABLE else None
        out.append(f"{example} (unavailable: {why})" if why else example)
    return out


def list_tasks() -> list[str]:
    """Example id of every registered task family."""
    _ensure_builtin()
    return [example for _, example, _ in FAMILIES]


def get_task(task_id: str) -> Task:
    """Build (once) and return the task for ``task_id``; a clear error if unknown."""
    _ensure_builtin()
    if task_id in BUILT:
        return BUILT[task_id]
    for pattern, _, factory in FAMILIES:
        m = pattern.fullmatch(task_id)
        if m:
            task = factory(m)
            BUILT[task_id] = task
            return task
    known = ", ".join(describe_tasks())
    raise UnknownTaskError(f"unknown task {task_id!r}; known tasks: {known}")


def is_registered(task_id: str) -> bool:
    """Whether ``task_id`` names a registered task, i.e. has an environment to evaluate in
    (converted external data, e.g. SMAC files, does not)."""
    try:
        get_task(task_id)
    except UnknownTaskError:
        return False
    except ImportError:  # a family whose optional extra is not installed (e.g. SMAX)
        return False
    return True


_BUILTIN_LOADED = False


def _ensure_builtin() -> None:
    global _BUILTIN_LOADED
    if not _BUILTIN_LOADED:
        _BUILTIN_LOADED = True
        from plcql_ray.envs import mpe  # noqa: F401, I001  (registers its tasks, first)
        from plcql_ray.envs import mamujoco  # noqa: F401
        from plcql_ray.envs import smax  # noqa: F401  (optional extra; builds lazily)
        from plcql_ray.envs import toy  # noqa: F401  (the PAR testbed)
