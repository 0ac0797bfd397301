"""Shipped behaviour-policy bundles: ``<dir>/<task-name>.npz`` (weights) + ``.json`` (facts).

The directory is ``$PLCQL_RAY_BEHAVIOUR_DIR`` if set (retrained weights), else the one in
the package (``plcql_ray/behaviour/weights``), so datasets regenerate without retraining.
The JSON records the training settings, the evaluation curve, which snapshot is the
expert and which the medium policy, the medium-replay schedule (which snapshot acted
for how many of the learner's env steps) and the reference returns.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plcql_ray.behaviour.policy import TeamPolicy
from plcql_ray.envs import Task, list_tasks

PACKAGE_DIR = Path(__file__).parent / "weights"


def weights_dir() -> Path:
    env = os.environ.get("PLCQL_RAY_BEHAVIOUR_DIR")
    return Path(env).expanduser() if env else PACKAGE_DIR


def bundle_name(task_id: str) -> str:
    return task_id.replace("/", "-")


@dataclass
class Bundle:
    meta: dict
    arrays: dict[str, np.ndarray]
    path: Path

    def policy(self, name: str, task, noise: float | None = None) -> TeamPolicy:
        """Snapshot ``name`` (e.g. ``expert``, ``medium``, ``s12``) as the learners' policy."""
        spec = task.spec
        if spec.action_kind == "continuous":
            low, high = spec.padded_bounds()
            pol = TeamPolicy.from_arrays(
                self.arrays,
                name,
                "continuous",
                low,
                high,
                noise=self.meta["noise"] if noise is None else noise,
            )
        else:
            valid = np.zeros((spec.n_agents, spec.num_actions_max), bool)
            for i, k in enumerate(spec.num_actions):
                valid[i, :k] = True
            pol = TeamPolicy.from_arrays(self.arrays, name, "discrete", valid=valid)
        return pol

    def opponent(self, task) -> TeamPolicy:
        low, high = task.opponent_bounds()
        return TeamPolicy.from_arrays(self.arrays, "opponents", "continuous", low, high, noise=0.0)


_CACHE: dict[Path, Bundle] = {}


def forget_bundle(path: Path) -> None:
    """Drop the cached copy of the bundle at ``path`` (after its files were rewritten)."""
    _CACHE.pop(path, None)


class MissingBundleError(FileNotFoundError):
    """No shipped behaviour policies for a task (the message says how to train them)."""


def load_bundle(task_id: str, directory: Path | None = None) -> Bundle:
    d = Path(directory) if directory else weights_dir()
    base = d / bundle_name(task_id)
    npz, js = base.with_suffix(".npz"), base.with_suffix(".json")
    if not (npz.exists() and js.exists()):
        raise MissingBundleError(
            f"no behaviour policies for task {task_id!r} in {d} (expected {npz.name} and "
            f"{js.name}); train them with `python -m plcql_ray.data train-behaviour --task "
            f"{task_id}`"
        )
    if base not in _CACHE:
        with np.load(npz) as z:
            arrays = {k: z[k] for k in z.files}
        _CACHE[base] = Bundle(json.loads(js.read_text()), arrays, base)
    return _CACHE[base]


def has_bundle(task_id: str, directory: Path | None = None) -> bool:
    d = Path(directory) if directory else weights_dir()
    base = d / bundle_name(task_id)
    return base.with_suffix(".npz").exists() and base.with_suffix(".json").exists()


def save_bundle(task_id: str, meta: dict, arrays: dict[str, np.ndarray], directory: Path) -> Path:
    """Write both files atomically (temp files, then rename)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    base = d / bundle_name(task_id)
    with tempfile.NamedTemporaryFile(dir=d, suffix=".npz", delete=False) as f:
        np.savez_compressed(f, **arrays)
        tmp_npz = f.name
    with tempfile.NamedTemporaryFile("w", dir=d, suffix=".json", delete=False) as f:
        json.dump(meta, f, indent=1, sort_keys=True)
        f.write("\n")
        tmp_js = f.name
    for tmp in (tmp_npz, tmp_js):
        os.chmod(tmp, 0o644)
    os.replace(tmp_npz, base.with_suffix(".npz"))
    os.replace(tmp_js, base.with_suffix(".json"))
    _CACHE.pop(base, None)
    _OPPONENTS.pop(task_id, None)
    return base


def shipped_tasks(directory: Path | None = None) -> list[str]:
    """Task ids with a bundle in ``directory`` (default: ``weights_dir()``), registry order."""
    return [t for t in list_tasks() if has_bundle(t, directory)]


def shipped_references(task_id: str) -> dict[str, float]:
    """Reference returns recorded with the shipped behaviour policies (may be empty)."""
    if not has_bundle(task_id):
        return {}
    refs = load_bundle(task_id).meta.get("reference_returns", {})
    return {k: float(v) for k, v in refs.items() if k in ("random", "expert") and v is not None}


def reference_returns(task: Task) -> dict[str, float | None]:
    """The task's reference returns: the shipped bundle's, where the registry has no
    measured value of its own (its uniform-random returns take precedence)."""
    refs = {"random": None, "expert": None, **shipped_references(task.spec.task_id)}
    for k, v in task.spec.reference_returns.items():
        if v is not None:
            refs[k] = v
    return refs


_OPPONENTS: dict[str, TeamPolicy] = {}


def shipped_opponent(task: Task) -> TeamPolicy:
    """The frozen fixed agents shipped with the task's bundle (loaded once per task)."""
    tid = task.spec.task_id
    if tid not in _OPPONENTS:
        _OPPONENTS[tid] = load_bundle(tid).opponent(task)
    return _OPPONENTS[tid]
