"""Datasets and run outputs on object storage (``s3://``, ``gs://``, any pyarrow URI).

Object stores have no rename, so nothing is made "complete" by moving a directory:

- **datasets**: written and validated in a local staging directory, then uploaded with
  ``card.json`` last. Readers need ``card.json`` (which lists every shard and its
  checksum), so a prefix whose upload stopped half-way is never taken for a dataset; a
  failed upload removes what it wrote.
- **training outputs** (``--output s3://...``): the run writes into a local staging
  directory under the cache and ``sync_up`` mirrors it after every checkpoint and at the
  end, each checkpoint's ``.complete`` marker after its files; ``--resume`` downloads the
  prefix first. Checkpoints pruned locally are deleted remotely.

Credentials and endpoints come from the usual environment (``AWS_ACCESS_KEY_ID``,
``AWS_ENDPOINT_URL`` for S3-compatible servers such as MinIO or moto, ...), as pyarrow
reads them. A missing bucket or key is a clear ``StorageError`` before anything runs.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from plcql_ray.core.config import ConfigError

# files that mark a directory (or a checkpoint inside it) complete: uploaded last
LAST = ("card.json", ".complete")


class StorageError(ConfigError):
    """A remote location that cannot be used (missing bucket or key, no access)."""


def is_uri(path: str | os.PathLike | None) -> bool:
    """Whether ``path`` names remote storage (``scheme://``, but not ``file://``)."""
    s = str(path or "")
    return "://" in s and not s.startswith("file://")


def resolve(uri: str):
    """``(pyarrow filesystem, path inside it)``; a clear error for an unusable URI."""
    import pyarrow.fs as pafs

    try:
        return pafs.FileSystem.from_uri(uri)
    except Exception as e:  # unknown scheme, bad credentials configuration, ...
        raise StorageError(f"{uri}: cannot open this location ({e})") from None


def _bucket(path: str) -> str:
    return path.split("/", 1)[0]


def require_bucket(uri: str) -> None:
    """The bucket (the first path component) must exist: we never create buckets."""
    import pyarrow.fs as pafs

    fs, path = resolve(uri)
    bucket = _bucket(path)
    try:
        info = fs.get_file_info(bucket)
    except OSError as e:
        raise StorageError(f"{uri}: cannot reach bucket {bucket!r} ({e})") from None
    if info.type == pafs.FileType.NotFound:
        raise StorageError(
            f"{uri}: bucket {bucket!r} does not exist (create it first; "
            "check AWS_ENDPOINT_URL and the credentials if it does)"
        )


def listing(uri: str) -> dict[str, int]:
    """Every file under ``uri``: relative path -> size (empty if nothing is there)."""
    import pyarrow.fs as pafs

    fs, root = resolve(uri)
    root = root.rstrip("/")
    try:
        infos = fs.get_file_info(pafs.FileSelector(root, recursive=True, allow_not_found=True))
    except OSError as e:
        raise StorageError(f"{uri}: cannot list ({e})") from None
    return {i.path[len(root) + 1 :]: i.size for i in infos if i.type == pafs.FileType.File}


def require_file(uri: str, what: str = "file") -> None:
    """A missing key names itself, and the bucket when that is what is missing."""
    import pyarrow.fs as pafs

    require_bucket(uri)
    fs, path = resolve(uri)
    if fs.get_file_info(path).type != pafs.FileType.File:
        raise StorageError(f"{uri}: no such {what} (the bucket exists; the key does not)")


def _ordered(files: list[str]) -> list[str]:
    """Markers after everything else, so a reader never sees a marker before its files."""
    return sorted(files, key=lambda f: (Path(f).name in LAST, f))


def _upload(fs, local: Path, rel: str, root: str) -> None:
    with open(local / rel, "rb") as src, fs.open_output_stream(f"{root}/{rel}") as dst:
        shutil.copyfileobj(src, dst, 1 << 20)


def upload_dir(local: str | os.PathLike, uri: str) -> None:
    """Upload a complete local directory to ``uri`` (markers last). A failure removes
    what this call uploaded and raises StorageError naming the file."""
    require_bucket(uri)
    fs, root = resolve(uri)
    root = root.rstrip("/")
    local = Path(local)
    files = _ordered([str(p.relative_to(local)) for p in local.rglob("*") if p.is_file()])
    done: list[str] = []
    try:
        for rel in files:
            _upload(fs, local, rel, root)
            done.append(rel)
    except OSError as e:
        for sent in reversed(done):  # markers first: what is left never looks complete
            with contextlib.suppress(OSError):
                fs.delete_file(f"{root}/{sent}")
        raise StorageError(f"{uri}/{rel}: upload failed ({e}); nothing was left there") from None


def delete_prefix(uri: str) -> None:
    """Remove every file under ``uri``, markers first (so it stops looking complete)."""
    fs, root = resolve(uri)
    root = root.rstrip("/")
    for rel in reversed(_ordered(list(listing(uri)))):
        fs.delete_file(f"{root}/{rel}")


def download_dir(
    uri: str, local: str | os.PathLike, keep: Callable[[str], bool] | None = None
) -> int:
    """Copy every file under ``uri`` (those ``keep`` accepts, by relative path) into
    ``local`` (replacing it); returns the count."""
    fs, root = resolve(uri)
    root = root.rstrip("/")
    local = Path(local)
    if local.exists():
        shutil.rmtree(local)
    files = [rel for rel in listing(uri) if keep is None or keep(rel)]
    for rel in files:
        dst = local / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        with fs.open_input_stream(f"{root}/{rel}") as src, open(dst, "wb") as out:
            shutil.copyfileobj(src, out, 1 << 20)
    local.mkdir(parents=True, exist_ok=True)
    return len(files)


def sync_up(local: str | os.PathLike, uri: str, always: tuple[str, ...] = ()) -> int:
    """Mirror ``local`` to ``uri``: new files and files whose size changed (plus those
    named in ``always``, whose content may change at the same size), markers last; files
    gone locally are deleted remotely (their checkpoint's marker first). Returns the
    number of files uploaded."""
    fs, root = resolve(uri)
    root = root.rstrip("/")
    local = Path(local)
    remote = listing(uri)
    here = {
        str(p.relative_to(local)): p.stat().st_size
        for p in local.rglob("*")
        if p.is_file() and not p.name.endswith(".tmp")
    }
    gone = [r for r in remote if r not in here]
    for rel in reversed(_ordered(gone)):
        with contextlib.suppress(OSError):
            fs.delete_file(f"{root}/{rel}")
    # directories gone locally (pruned checkpoints): also the markers S3 keeps for them
    dirs = {str(Path(r).parent) for r in gone} - {"."}
    for d in sorted(dirs, key=len, reverse=True):
        if not (local / d).exists():
            with contextlib.suppress(OSError):
                fs.delete_dir(f"{root}/{d}")
    send = [r for r, size in here.items() if remote.get(r) != size or Path(r).name in always]
    for rel in _ordered(send):
        try:
            _upload(fs, local, rel, root)
        except OSError as e:
            raise StorageError(f"{uri}/{rel}: upload failed ({e})") from None
    return len(send)


def staging_dir(uri: str) -> Path:
    """The local directory a run writing to ``uri`` works in (under the cache)."""
    from plcql_ray.paths import cache_dir

    tag = hashlib.sha256(uri.encode()).hexdigest()[:12]
    name = uri.split("://", 1)[1].strip("/").replace("/", "-")[-60:]
    return cache_dir() / "staging" / f"{name}-{tag}"


def _not_a_checkpoint(rel: str) -> bool:
    """Files outside Tune's ``checkpoint_*`` directories (what a report or a resume reads
    here; Tune reads its checkpoints from the storage itself)."""
    return not any(part.startswith("checkpoint_") for part in rel.split("/"))


@dataclass(frozen=True)
class Output:
    """Where a command's outputs go: a local directory, or a URI (``s3://bucket/prefix``).

    ``local`` is the directory this process reads and writes: the directory itself, or
    for a URI a staging copy under the cache, filled by ``pull`` and sent by ``push``.
    Ray Tune writes its trials straight to the storage (``tune_storage``), so a grid's
    checkpoints never depend on the machine that started it."""

    local: Path
    uri: str | None = None

    @classmethod
    def of(cls, target: str | os.PathLike) -> Output:
        s = str(target)
        if s.startswith("file://"):
            return cls(Path(s[len("file://") :]))
        if is_uri(s):
            uri = s.rstrip("/")
            return cls(staging_dir(uri), uri)
        return cls(Path(s).expanduser())

    def __str__(self) -> str:
        return self.uri or str(self.local)

    def check(self, flag: str = "--output") -> None:
        """A usable location: the bucket exists, or the local path is not a file."""
        if self.uri:
            require_bucket(self.uri)
        elif self.local.exists() and not self.local.is_dir():
            raise ConfigError(f"{flag} {self.local}: is a file, not a directory")

    def has(self, rel: str) -> bool:
        """Whether the file ``rel`` (relative to the output) is there."""
        if self.uri is None:
            return (self.local / rel).is_file()
        import pyarrow.fs as pafs

        fs, root = resolve(self.uri)
        return fs.get_file_info(f"{root.rstrip('/')}/{rel}").type == pafs.FileType.File

    def is_empty(self) -> bool:
        if self.uri is None:
            return not self.local.is_dir() or not any(self.local.iterdir())
        return not listing(self.uri)

    def pull(self) -> None:
        """Refresh the staging copy from the storage, Tune's checkpoints left out (no-op
        for a local output)."""
        if self.uri is not None:
            download_dir(self.uri, self.local, keep=_not_a_checkpoint)

    def push(self, files: Iterable[str]) -> None:
        """Upload these files of the staging copy (relative paths, markers last); never
        deletes, so what Tune wrote to the storage meanwhile stays (no-op locally)."""
        if self.uri is None:
            return
        fs, root = resolve(self.uri)
        root = root.rstrip("/")
        for rel in _ordered([f for f in files if (self.local / f).is_file()]):
            try:
                _upload(fs, self.local, rel, root)
            except OSError as e:
                raise StorageError(f"{self.uri}/{rel}: upload failed ({e})") from None

    def push_top(self, also: Iterable[str] = ()) -> None:
        """Push the files directly in the output (the command's own: grid file, report,
        tables, pictures) and ``also``; Tune's experiment folders are left alone."""
        if self.uri is not None and self.local.is_dir():
            self.push([p.name for p in self.local.iterdir() if p.is_file()] + list(also))

    def tune_storage(self) -> tuple[str, Any]:
        """``(storage_path, storage_filesystem)`` for Tune's ``RunConfig``."""
        if self.uri is None:
            return str(self.local.resolve()), None
        fs, root = resolve(self.uri)
        return root.rstrip("/"), fs

    def tune_experiment(self, name: str) -> tuple[str, Any]:
        """``(path, filesystem)`` of the Tune experiment ``name`` in this output, as
        ``Tuner.can_restore`` and ``Tuner.restore`` take them."""
        root, fs = self.tune_storage()
        return f"{root}/{name}", fs
