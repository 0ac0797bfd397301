"""Datasets built on first use into the cache directory (see plcql_ray.paths)."""

from __future__ import annotations

from pathlib import Path

from plcql_ray.paths import dataset_cache_path

# transitions collected for each quality when a dataset is built on demand
DEFAULT_TRANSITIONS = {"random": 50_000}


def ensure_dataset(task: str, quality: str, transitions: int | None = None,
                   seed: int = 0, progress: bool = True) -> Path:
    """Path of the cached (task, quality) dataset, collecting it first if absent."""
    from plcql_ray.data.collect import QUALITIES, collect

    n = transitions or DEFAULT_TRANSITIONS.get(quality)
    path = dataset_cache_path(task, quality, "default" if transitions is None else str(n))
    if (path / "card.json").exists():
        return path
    if quality not in QUALITIES or n is None:
        raise ValueError(
            f"no cached {task}/{quality} dataset at {path}, and quality {quality!r} cannot be "
            f"built here yet (buildable: {', '.join(QUALITIES)}); pass --dataset PATH"
        )
    print(f"building the {task}/{quality} dataset ({n} transitions) into {path} ...", flush=True)
    collect(task, quality, n, path, seed=seed, overwrite=True, progress=progress)
    return path
