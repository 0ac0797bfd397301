"""Task registry: the one place that knows how to build each task's environment."""

from plcql_ray.envs.registry import get_task, is_registered, list_tasks
from plcql_ray.envs.task import Task, TaskSpec, UnknownTaskError, register_task

__all__ = [
    "Task",
    "TaskSpec",
    "UnknownTaskError",
    "get_task",
    "is_registered",
    "list_tasks",
    "register_task",
]
