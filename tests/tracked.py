"""Reading what a tracked run left: an MLflow store's runs and W&B's offline run files."""

from __future__ import annotations

import json
import struct
from pathlib import Path


def mlflow_runs(uri: str, project: str = "plcql_ray") -> list[dict]:
    """Every run of the MLflow experiment: name, status, params, metric histories (by
    step) and artifact paths."""
    from mlflow.tracking import MlflowClient

    c = MlflowClient(tracking_uri=uri)
    exp = c.get_experiment_by_name(project)
    assert exp is not None, f"no MLflow experiment {project!r} in {uri}"
    out = []
    for r in c.search_runs([exp.experiment_id]):
        rid = r.info.run_id
        out.append(
            {
                "id": rid,
                "name": r.info.run_name,
                "status": r.info.status,
                "params": r.data.params,
                "tags": r.data.tags,
                "metrics": {
                    k: {m.step: m.value for m in c.get_metric_history(rid, k)}
                    for k in r.data.metrics
                },
                "artifacts": _artifacts(c, rid),
            }
        )
    return out


def _artifacts(c, rid, path=None) -> list[str]:
    out = []
    for f in c.list_artifacts(rid, path):
        out += _artifacts(c, rid, f.path) if f.is_dir else [f.path]
    return out


_BLOCK = 32768  # W&B's transaction log: LevelDB's log format, 32 KiB blocks


def _records(path: Path):
    data = path.read_bytes()
    assert data[:4] == b":W&B", f"{path}: not a W&B run file"
    pos, buf = 7, b""
    while pos + 7 <= len(data):
        left = _BLOCK - pos % _BLOCK
        if left < 7:
            pos += left
            continue
        _crc, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        if kind == 0 and length == 0:
            pos += left
            continue
        chunk = data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind == 1:
            yield chunk
        elif kind == 2:
            buf = chunk
        elif kind == 3:
            buf += chunk
        elif kind == 4:
            yield buf + chunk
            buf = b""


def wandb_offline_runs(wandb_dir: Path) -> list[dict]:
    """Each offline run under ``wandb_dir``: id, name, config, history rows (with their
    ``_step``), saved files, exit code."""
    from wandb.proto import wandb_internal_pb2 as pb2

    runs = []
    for run_dir in sorted(Path(wandb_dir).glob("**/offline-run-*")):
        info = {"dir": run_dir, "config": {}, "history": [], "files": [], "exit": None}
        for f in run_dir.glob("run-*.wandb"):
            for data in _records(f):
                r = pb2.Record()
                r.ParseFromString(data)
                kind = r.WhichOneof("record_type")
                if kind == "run":
                    info.update(id=r.run.run_id, name=r.run.display_name, group=r.run.run_group)
                    for item in r.run.config.update:
                        info["config"][item.key] = json.loads(item.value_json)
                elif kind == "config":
                    for item in r.config.update:
                        info["config"][item.key] = json.loads(item.value_json)
                elif kind == "history":
                    info["history"].append(
                        {
                            (i.key or "/".join(i.nested_key)): json.loads(i.value_json)
                            for i in r.history.item
                        }
                    )
                elif kind == "files":
                    info["files"] += [x.path for x in r.files.files]
                elif kind == "exit":
                    info["exit"] = r.exit.exit_code
        runs.append(info)
    return runs
