"""Where generated files go.

- Cache (datasets built on first use, behaviour-policy rollouts): ``$PLCQL_RAY_CACHE``,
  else ``$XDG_CACHE_HOME/plcql_ray``, else ``~/.cache/plcql_ray``.
- Results (training runs, sweeps, experiment grids): ``$PLCQL_RAY_RESULTS``, else
  ``./results``; a URI there (``s3://bucket/results``) sends every command's outputs to
  object storage.

Nothing here is ever written inside the git checkout unless a user points it there.
"""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """Root of the dataset cache (created on demand by writers, not here)."""
    env = os.environ.get("PLCQL_RAY_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "plcql_ray"


def results_location(*parts: str) -> str:
    """Where an output goes when ``--output`` is not given: ``parts`` under the results
    root, a local path or a URI (joined with "/")."""
    root = os.environ.get("PLCQL_RAY_RESULTS") or "results"
    if "://" in root and not root.startswith("file://"):
        return "/".join([root.rstrip("/"), *parts])
    return str(Path(root.removeprefix("file://")).expanduser().joinpath(*parts))


def dataset_cache_path(task: str, quality: str, scale: str = "default") -> Path:
    """Canonical cache location of a built dataset, e.g. ``<cache>/datasets/mpe-spread/random``."""
    name = task.replace("/", "-")
    sub = quality if scale == "default" else f"{quality}-{scale}"
    return cache_dir() / "datasets" / name / sub
