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


# The YAML files a user runs by name. In a checkout they are the repository's folders;
# an installed package carries copies under plcql_ray/_files/ (setup.py puts them there
# when the wheel is built). "configs" is tune_configs/: `train --config` files and
# `tune` sweeps (a sweep is a file with a top-level `tasks:` list).
SHIPPED = {"experiments": "experiments", "configs": "tune_configs"}
_PACKAGE = Path(__file__).resolve().parent


def shipped_roots(kind: str) -> list[Path]:
    """Where ``kind`` ("experiments" or "configs") files are looked up, in order: the
    current directory's folder, the checkout's, the installed package's."""
    folder = SHIPPED[kind]
    roots = [Path(folder), _PACKAGE.parent / folder, _PACKAGE / "_files" / folder]
    out: list[Path] = []
    for r in roots:
        if r.is_dir() and not any(r.resolve() == o.resolve() for o in out):
            out.append(r)
    return out


def find_shipped(kind: str, path: str | Path) -> Path:
    """``path`` itself where it exists; else ``path`` (``.yaml`` optional) under each
    root of :func:`shipped_roots`; else a bare name found once anywhere below the first
    root that has it. Returns ``path`` unchanged when nothing matches (the caller says
    the file does not exist). Several files of one bare name in one root: ValueError."""
    path = Path(path)
    if path.exists() or path.is_absolute():
        return path
    rel = path if path.suffix in (".yaml", ".yml") else path.with_name(path.name + ".yaml")
    for root in shipped_roots(kind):
        for p in (root / path, root / rel):
            if p.is_file():
                return p
    if len(path.parts) == 1:
        for root in shipped_roots(kind):
            found = sorted(root.glob(f"**/{rel.name}"))
            if len(found) > 1:
                raise ValueError(
                    f"{path}: several {kind} files have that name: "
                    f"{', '.join(str(f.relative_to(root)) for f in found)}; "
                    "give the path"
                )
            if found:
                return found[0]
    return path


def is_sweep(y: object) -> bool:
    """A tune_configs/ file that is a sweep (``tasks:``), not a ``train --config`` file."""
    return isinstance(y, dict) and "tasks" in y


def shipped_names(kind: str, sweeps: bool | None = None) -> list[str]:
    """The names a user can give for ``kind`` (first root that has each), without
    ``.yaml``; for "configs", ``sweeps`` keeps only sweeps (True) or only train
    configurations (False). The sweeps' base settings (defaults.yaml) are neither."""
    import yaml

    names: dict[str, None] = {}
    for root in shipped_roots(kind):
        for f in sorted(root.glob("**/*.yaml")):
            if kind == "configs":
                if f.name == "defaults.yaml":
                    continue
                try:
                    if is_sweep(yaml.safe_load(f.read_text())) != sweeps:
                        continue
                except yaml.YAMLError:
                    continue
            names.setdefault(f.relative_to(root).with_suffix("").as_posix(), None)
    return list(names)


def missing_shipped(kind: str, sweeps: bool | None = None) -> str:
    """The message for a file that is not there, naming what can be given by name."""
    what = {"experiments": "experiment", "configs": "sweep" if sweeps else "config"}[kind]
    names = shipped_names(kind, sweeps)
    return f"no such {what} file" + (f"; by name: {', '.join(names)}" if names else "")
