"""Datasets built on demand into the cache directory (see plcql_ray.paths).

Two scales: ``small`` (50k transitions per quality, medium-replay capped at 50k, for the
quickstart, tests and fast sweeps) and ``paper`` (OMAR's sizes: 1M transitions for
random, medium and expert; medium-replay as collected). A built dataset lives at
``<cache>/datasets/<task>/<quality>-<scale>[-seed<S>]``; every write is atomic, so a
build that is interrupted resumes with the first quality that is not complete.
"""

from __future__ import annotations

import contextlib
import errno
import os
from pathlib import Path

from plcql_ray.core.config import ConfigError
from plcql_ray.data.collect import ALL_QUALITIES, collect
from plcql_ray.data.schema import DatasetError
from plcql_ray.data.validate import read_card
from plcql_ray.envs import get_task
from plcql_ray.paths import dataset_cache_path

SCALES: dict[str, dict[str, int | None]] = {
    "small": {
        "random": 50_000,
        "medium-replay": 50_000,
        "medium": 50_000,
        "expert": 50_000,
        "mixed": 50_000,
        "coverage": 20_000,
    },
    "paper": {
        "random": 1_000_000,
        "medium-replay": None,
        "medium": 1_000_000,
        "expert": 1_000_000,
        "mixed": 1_000_000,
        "coverage": 100_000,
    },
}


def scale_transitions(scale: str, quality: str) -> int | None:
    if scale not in SCALES:
        raise ConfigError(f"unknown scale {scale!r}; known: {', '.join(SCALES)}")
    return SCALES[scale][quality]


def cached_path(task: str, quality: str, scale: str = "small", seed: int = 0) -> Path:
    return dataset_cache_path(task, quality, scale if seed == 0 else f"{scale}-seed{seed}")


def scale_label(path: Path, quality: str) -> str:
    """The ``<scale>[-seed<S>]`` part of a cached dataset's directory (the inverse of
    ``cached_path``); the whole directory name for datasets placed there by hand."""
    name = Path(path).name
    return name[len(quality) + 1 :] if name.startswith(quality + "-") else name


def is_complete(path: Path) -> bool:
    if not (path / "card.json").exists():
        return False
    try:
        card = read_card(path)
    except DatasetError:
        return False
    return all((path / s["file"]).exists() for s in card.shards)


def ensure_dataset(
    task: str,
    quality: str,
    transitions: int | None = None,
    seed: int = 0,
    progress: bool = True,
    scale: str = "small",
) -> Path:
    """Path of the cached (task, quality) dataset, collecting it first if absent.

    ``transitions`` overrides the scale's size (cached under that number instead).
    """
    own = get_task(task).qualities
    if quality not in ALL_QUALITIES and quality not in own:
        raise ConfigError(
            f"unknown quality {quality!r}; available: "
            f"{', '.join(dict.fromkeys(ALL_QUALITIES + tuple(own)))}"
        )
    if transitions is None:
        n = scale_transitions(scale, quality)
        path = cached_path(task, quality, scale, seed)
    else:
        n, path = transitions, cached_path(task, quality, str(transitions), seed)
    if is_complete(path):
        return path
    with build_lock(path):
        if is_complete(path):  # another process built it while this one waited
            print(f"{task}/{quality}: built by another process meanwhile ({path})", flush=True)
            return path
        return _build_locked(task, quality, n, path, seed, progress)


@contextlib.contextmanager
def build_lock(path: Path):
    """One builder per dataset directory across processes (an advisory ``flock`` on
    ``<path>.lock``); others wait, then find it complete. A cache that cannot be written
    is a clear error, not a traceback."""
    import fcntl

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        f = open(path.parent / f".{path.name}.lock", "a+")  # noqa: SIM115 (held below)
    except OSError as e:
        raise ConfigError(
            f"dataset cache {path.parent}: cannot write ({e.strerror}); set "
            "PLCQL_RAY_CACHE to a writable directory"
        ) from None
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"waiting: another process is building {path} ...", flush=True)
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _build_locked(
    task: str, quality: str, n: int | None, path: Path, seed: int, progress: bool
) -> Path:
    if n is None:
        size = "as collected"
    elif quality == "medium-replay":  # the behaviour learner's own history, capped
        size = f"the behaviour learner's transitions until medium, at most {n}"
    else:
        size = f"{n} transitions"
    print(f"building the {task}/{quality} dataset ({size}) into {path} ...", flush=True)
    try:
        card = collect(task, quality, n, path, seed=seed, overwrite=True, progress=progress)
    except OSError as e:  # the writer removed its temporary directory: nothing is kept
        if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES):
            why = os.strerror(e.errno)
            raise DatasetError(
                f"{path}: cannot write the dataset ({why}); nothing was "
                "kept. Free space or set PLCQL_RAY_CACHE elsewhere"
            ) from None
        raise
    if card is not None:
        print(
            f"built {task}/{quality}: {card.transitions} transitions, {card.episodes} episodes",
            flush=True,
        )
    return path


def build(
    task: str, scale: str = "small", seed: int = 0, qualities=None, progress: bool = True, log=print
) -> dict[str, Path]:
    """All qualities of ``task`` at ``scale`` into the cache; complete ones are kept."""

    t = get_task(task)  # unknown task: fail before anything is written
    out = {}
    for q in qualities or t.qualities:
        path = cached_path(task, q, scale, seed)
        if is_complete(path):
            log(f"{task}/{q}: complete, kept ({path})")
        else:
            ensure_dataset(task, q, seed=seed, progress=progress, scale=scale)
        out[q] = path
    return out
