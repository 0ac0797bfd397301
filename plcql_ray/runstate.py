"""A training run's state on disk, and the checks that keep it sound.

- **Checkpoints** are written to a temporary directory, every file's SHA-256 recorded in
  its ``.complete`` marker, then renamed into place; ``--resume`` takes the newest
  checkpoint whose files all match (a truncated or altered one is skipped with a
  warning) and fails clearly when none is intact.
- **Run identity** (``run.json``): what a checkpoint only makes sense with (task,
  dataset, variant, network shapes and every training field). ``--resume`` into a
  directory made by a different run refuses, naming the field; budget and logging
  settings may change and are recorded.
- **Resources**: what a job needs (learner CPUs/GPUs, a CPU for Ray Data's tasks) against
  what the cluster has, before anything is scheduled, so a job that cannot fit fails in
  seconds with the flags that would fit instead of waiting forever.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import shutil
import sys
from pathlib import Path
from typing import Any

from plcql_ray.core.config import ConfigError

MARKER = ".complete"


class CheckpointError(ConfigError):
    """No intact checkpoint to resume from (the message says where and why)."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.name != MARKER)


def write_marker(ckpt: Path, updates: int) -> None:
    """Record the update count and every file's checksum (the checkpoint is complete)."""
    files = {str(p.relative_to(ckpt)): _sha256(p) for p in _files(ckpt)}
    tmp = ckpt / (MARKER + ".tmp")
    tmp.write_text(json.dumps({"updates": updates, "files": files}, indent=1))
    os.replace(tmp, ckpt / MARKER)


def read_marker(ckpt: Path) -> dict[str, Any] | None:
    m = ckpt / MARKER
    if not m.exists():
        return None
    text = m.read_text().strip()
    try:
        d = json.loads(text)
    except json.JSONDecodeError:
        return None
    if isinstance(d, int):  # checkpoints from before checksums: the count alone
        return {"updates": d, "files": None}
    return d if isinstance(d, dict) and "updates" in d else None


def verify(ckpt: Path) -> str | None:
    """None if the checkpoint is intact, else why not."""
    marker = read_marker(ckpt)
    if marker is None:
        return "not marked complete"
    files = marker.get("files")
    if files is None:
        return None  # an older checkpoint without checksums: trusted as before
    have = {str(p.relative_to(ckpt)) for p in _files(ckpt)}
    missing = sorted(set(files) - have)
    if missing:
        return f"missing file(s) {missing[:3]}"
    for rel, digest in files.items():
        if _sha256(ckpt / rel) != digest:
            return f"{rel}: checksum mismatch (truncated or altered)"
    return None


def save_checkpoint(algo, out: Path, updates: int, keep: int = 3) -> Path:
    """Atomic: written to a temporary directory, checksummed, then renamed."""
    root = out / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"update_{updates:08d}"
    tmp = root / f".tmp-update_{updates:08d}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        algo.save_to_path(str(tmp.resolve()))
        write_marker(tmp, updates)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # never a half-written checkpoint
        raise
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    for old in sorted(p for p in root.glob("update_*") if p != final)[: -keep or None]:
        shutil.rmtree(old, ignore_errors=True)
    return final


# ---- loading state without running code ------------------------------------------------
# What RLlib's state files of this package's checkpoints are made of: containers, NumPy
# arrays, dtypes and scalars (torch tensors are converted to NumPy before saving). Every
# other global a pickle asks for (a function, a class to construct) is refused, so a
# tampered or foreign checkpoint cannot run code when it is loaded: the same guarantee as
# torch.load(weights_only=True), for RLlib's files.
_PLAIN_DATA = {
    ("collections", "OrderedDict"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "complex"),
    ("builtins", "bytearray"),
    ("builtins", "slice"),
    ("builtins", "range"),
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    *(
        (m, n)
        for m in ("numpy._core.multiarray", "numpy.core.multiarray")
        for n in ("scalar", "_reconstruct")
    ),
    *((m, "_frombuffer") for m in ("numpy._core.numeric", "numpy.core.numeric")),
}


class UnsafeCheckpointError(CheckpointError):
    """A checkpoint state file asked for something other than plain data."""


class _StateUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in _PLAIN_DATA:
            return super().find_class(module, name)
        raise UnsafeCheckpointError(
            f"needs {module}.{name}, which is not plain data (unpickling it could run "
            "code); refused"
        )


def load_state(f) -> Any:
    """Unpickle a state file (an open binary file) as plain data only."""
    return _StateUnpickler(f).load()


class _StatePickle:
    """Stands in for RLlib's ``pickle`` module while a checkpoint is restored: loads
    go through ``load_state``, everything else is the real module."""

    def __init__(self, real):
        self._real = real

    def load(self, f, *a, **k):
        return load_state(f)

    def loads(self, data, *a, **k):
        import io

        return load_state(io.BytesIO(data))

    def __getattr__(self, name):
        return getattr(self._real, name)


@contextlib.contextmanager
def state_unpickling(path):
    """While restoring from ``path``: RLlib's checkpoint code reads its state files as
    plain data only; a refusal names the checkpoint."""
    import ray.rllib.utils.checkpoints as rllib_ckpt

    real = rllib_ckpt.pickle
    rllib_ckpt.pickle = _StatePickle(real)
    try:
        yield
    except UnsafeCheckpointError as e:
        if getattr(e, "located", False):  # already named by an inner (sub-component) restore
            raise
        err = UnsafeCheckpointError(f"{path}: a checkpoint state file {e}")
        err.located = True
        raise err from None
    finally:
        rllib_ckpt.pickle = real


def latest_intact(out: Path, warn=None) -> tuple[Path, int] | None:
    """The newest checkpoint whose files match their checksums, and its update count.
    Damaged newer ones are reported through ``warn``; ``CheckpointError`` if there are
    checkpoints but none is intact; None if there are none."""
    warn = warn or (lambda m: print(f"warning: {m}", file=sys.stderr, flush=True))
    root = out / "checkpoints"
    cks = sorted(root.glob("update_*"), reverse=True) if root.exists() else []
    bad = []
    for ck in cks:
        why = verify(ck)
        if why is None:
            for b, reason in bad:
                warn(f"checkpoint {b} is damaged ({reason}); resuming from {ck.name} instead")
            return ck, int(read_marker(ck)["updates"])
        bad.append((ck, why))
    if bad:
        raise CheckpointError(
            f"{root}: no intact checkpoint to resume from ("
            + "; ".join(f"{b.name}: {r}" for b, r in bad)
            + ")"
        )
    return None


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The rows of ``metrics.jsonl``. A driver killed while appending leaves a truncated
    last line: it is dropped (its iteration is redone after the resume); a bad line
    anywhere else is an error naming it."""
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                print(f"warning: {path}: dropped a truncated last line", file=sys.stderr)
                break
            raise CheckpointError(f"{path}:{i + 1}: not a JSON line") from None
    return rows


def module_state(ckpt: Path) -> dict[str, Any]:
    """A checkpoint's RLModule parameters (read as plain data, never running code),
    flattened to ``"/module/key/..." -> array``: to compare runs or read weights without
    Ray."""
    files = sorted(ckpt.rglob("rl_module/*/module_state.pkl"))
    if not files:
        raise CheckpointError(f"{ckpt}: no rl_module/*/module_state.pkl")
    flat: dict[str, Any] = {}

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                walk(f"{prefix}/{k}", x)
        else:
            flat[prefix] = v

    for f in files:
        with open(f, "rb") as fh:
            walk(f"/{f.parent.name}", load_state(fh))
    return flat


# ---- run identity ---------------------------------------------------------------------
RUN_FILE = "run.json"
# settings that may change between a run and its resume (budgets, logging, placement)
SAFE_TO_CHANGE = (
    "num_updates",
    "eval_every",
    "eval_episodes",
    "eval_workers",
    "checkpoint_every",
    "quiet",
    "num_cpus_per_learner",
)
# PLCQL fields that only change how fast, not what, is computed
SAFE_TRAINING = ("compile", "penalty_precision", "penalty_chunk")


def run_identity(s: dict[str, Any], card, training: dict[str, Any]) -> dict[str, Any]:
    return {
        "task": card.task,
        "quality": card.quality,
        "dataset": s.get("dataset"),
        "dataset_shards": [sh.get("sha256") for sh in card.shards],
        **{
            k: s[k]
            for k in (
                "batch_size",
                "num_learners",
                "seed",
                "updates_per_iteration",
                *SAFE_TO_CHANGE,
            )
            if k in s
        },
        "training": training,
    }


def check_resume(out: Path, now: dict[str, Any]) -> list[str]:
    """Compare this run with the one that made ``out``; raise ConfigError naming the first
    field that may not change; returns the changed safe settings (to record)."""
    f = out / RUN_FILE
    if not f.exists():
        return []
    before = json.loads(f.read_text())
    changed: list[str] = []
    run_keys = (set(before) | set(now)) - {"training", "dataset", "resumes"}
    _compare(
        out,
        {k: before.get(k) for k in run_keys},
        {k: now.get(k) for k in run_keys},
        SAFE_TO_CHANGE,
        "",
        changed,
    )
    _compare(
        out,
        before.get("training", {}),
        now.get("training", {}),
        SAFE_TRAINING,
        "training.",
        changed,
    )
    return changed


def _compare(out: Path, before: dict, now: dict, safe, prefix: str, changed: list) -> None:
    for key in sorted(set(before) | set(now)):
        if before.get(key) == now.get(key):
            continue
        if key in safe:
            changed.append(f"{prefix}{key}: {before.get(key)} -> {now.get(key)}")
            continue
        raise ConfigError(
            f"--resume {out}: {prefix}{key} was {before.get(key)!r}, now {now.get(key)!r}; "
            "a checkpoint only continues the run that wrote it (use a new --output)"
        )


def write_identity(out: Path, ident: dict[str, Any], changes: list[str]) -> None:
    f = out / RUN_FILE
    history = json.loads(f.read_text()).get("resumes", []) if f.exists() else []
    if changes:
        history.append(changes)
    tmp = out / (RUN_FILE + ".tmp")
    tmp.write_text(json.dumps({**ident, "resumes": history}, indent=1, default=str))
    os.replace(tmp, f)


# ---- resources --------------------------------------------------------------------------
DATA_CPUS = 1.0  # Ray Data's file listing and read tasks run outside the learners


def check_resources(s: dict[str, Any], nodes: list[dict[str, float]]) -> None:
    """Refuse a job the cluster cannot hold, naming the resource and the flags that fit.

    ``nodes``: per alive node its resources (``CPU``, ``GPU``). The learners are actors
    that each need ``num_cpus_per_learner`` CPUs (and GPUs) on one node; Ray Data's tasks
    need a CPU outside them; evaluation runs after the updates, in the freed CPUs.
    """
    L = max(int(s["num_learners"]), 0)
    cpl, gpl = float(s["num_cpus_per_learner"]), float(s["num_gpus_per_learner"])
    total_cpu = sum(n.get("CPU", 0.0) for n in nodes)
    total_gpu = sum(n.get("GPU", 0.0) for n in nodes)
    if L == 0:  # the learner is this process
        return
    need_cpu = L * cpl + DATA_CPUS
    if gpl > 0 and L * gpl > total_gpu:
        fit = int(total_gpu // gpl)
        raise ConfigError(
            f"resources: {L} learners x {gpl:g} GPU = {L * gpl:g} GPUs asked, the cluster "
            f"has {total_gpu:g}; fits: --num-learners {fit}"
            if fit
            else f"resources: {L * gpl:g} GPUs asked, the cluster has none; use "
            "--num-gpus-per-learner 0"
        )
    if need_cpu > total_cpu:
        fit = int((total_cpu - DATA_CPUS) // cpl) if cpl else 0
        hint = f"--num-learners {fit}" if fit >= 1 else "--num-learners 0 (learn in this process)"
        raise ConfigError(
            f"resources: {L} learners x {cpl:g} CPU + {DATA_CPUS:g} for the data tasks = "
            f"{need_cpu:g} CPUs asked, the cluster has {total_cpu:g}; fits: {hint}"
            + (
                f" or --num-cpus-per-learner {max(0.5, (total_cpu - DATA_CPUS) / L):g}"
                if L and total_cpu > DATA_CPUS
                else ""
            )
        )
    biggest = max((n.get("CPU", 0.0) for n in nodes), default=0.0)
    if cpl > biggest:
        raise ConfigError(
            f"resources: a learner asks for {cpl:g} CPUs on one node, the largest node has "
            f"{biggest:g}; use --num-cpus-per-learner {biggest:g}"
        )
