"""Task registry: the one place that knows how to build each task's environment."""

from plcql_ray.envs.registry import (
    Task,
    TaskSpec,
    UnknownTaskError,
    get_task,
    is_registered,
    list_tasks,
    register_task,
)

__all__ = ["Task", "TaskSpec", "UnknownTaskError", "get_task", "is_registered", "list_tasks",
           "register_task"]
