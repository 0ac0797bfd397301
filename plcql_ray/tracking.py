"""Run tracking in MLflow or Weights & Biases (``--track mlflow|wandb``, or ``track:`` in
a YAML file), beside the TensorBoard events every run writes.

``train`` logs through each tracker's client: the resolved configuration as parameters,
every row of ``metrics.jsonl`` as metrics at its update count, and ``curves.png``,
``result.json`` and ``metrics.csv`` as artifacts; a resumed run continues the same
tracked run (its ids are kept in ``tracking.json`` in the output). ``tune`` and
``experiments`` use Ray Tune's own callbacks (``MLflowLoggerCallback``,
``WandbLoggerCallback``): one tracked run per trial with its configuration, every
result and (MLflow) the trial's files, and one more run holding the report.

Where the records go is each tool's own setting: ``MLFLOW_TRACKING_URI`` (a server, or
a local ``sqlite:///mlflow.db``, MLflow's default) or ``--track-uri``; W&B's login, or
``WANDB_MODE=offline`` to keep runs on disk for a later ``wandb sync``, and ``WANDB_DIR``.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from plcql_ray.core.config import ConfigError

BACKENDS = ("mlflow", "wandb")
DEFAULT_PROJECT = "plcql_ray"
IDS_FILE = "tracking.json"  # a run's tracked-run ids, so that --resume continues them
_MODULES = {"mlflow": "mlflow", "wandb": "wandb"}


@dataclass(frozen=True)
class Tracking:
    """Which trackers a command logs to, under which project (MLflow experiment / W&B
    project), and MLflow's tracking URI (None: ``MLFLOW_TRACKING_URI`` or MLflow's
    default)."""

    backends: tuple[str, ...] = ()
    project: str = DEFAULT_PROJECT
    uri: str | None = None

    def __bool__(self) -> bool:
        return bool(self.backends)

    @classmethod
    def of(cls, value: Any, where: str = "track") -> Tracking:
        """From YAML or the command line: ``mlflow``, ``mlflow,wandb``, a list of them, or
        a mapping ``{backends: [...], project: NAME, uri: URI}``."""
        if value is None or value == [] or value == "":
            return cls()
        project, uri = DEFAULT_PROJECT, None
        if isinstance(value, Mapping):
            bad = sorted(set(value) - {"backends", "project", "uri"})
            if bad:
                raise ConfigError(f"{where}: unknown key(s) {bad}; known: backends, project, uri")
            project = str(value.get("project") or DEFAULT_PROJECT)
            uri = value.get("uri")
            value = value.get("backends") or []
        items = value.split(",") if isinstance(value, str) else value
        if not isinstance(items, list | tuple):
            raise ConfigError(
                f"{where}: expected a tracker name ({', '.join(BACKENDS)}), a "
                f"list of them or a mapping, got {value!r}"
            )
        names = tuple(dict.fromkeys(str(x).strip() for x in items if str(x).strip()))
        bad = [n for n in names if n not in BACKENDS]
        if bad:
            raise ConfigError(f"{where}: unknown tracker(s) {bad}; known: {', '.join(BACKENDS)}")
        return cls(names, project, None if uri is None else str(uri))

    def to_dict(self) -> dict[str, Any] | None:
        """As a YAML ``track:`` mapping (None when nothing is tracked)."""
        if not self.backends:
            return None
        return {"backends": list(self.backends), "project": self.project, "uri": self.uri}

    def override(
        self, backends: list[str] | None, project: str | None = None, uri: str | None = None
    ) -> Tracking:
        """The command line over the file: flags given replace the file's values."""
        t = Tracking.of(backends, "--track") if backends else self
        return Tracking(t.backends, project or self.project, uri or self.uri)

    def check(self) -> None:
        """Each tracker's package is installed (before anything runs)."""
        import importlib.util

        for b in self.backends:
            if importlib.util.find_spec(_MODULES[b]) is None:
                raise ConfigError(
                    f"--track {b}: the {b} package is not installed (pip install 'plcql_ray[{b}]')"
                )

    def env(self) -> None:
        """MLflow's URI for the processes Ray starts (Tune's callbacks run in this one, but
        a trial's own code may log too)."""
        if "mlflow" in self.backends and self.uri:
            os.environ["MLFLOW_TRACKING_URI"] = self.uri

    # -- Tune: Ray's integrations ------------------------------------------------------
    def tune_callbacks(self, group: str, resolve: Callable[[dict], dict] | None = None) -> list:
        """Ray Tune's logger callbacks, one tracked run per trial; ``resolve(config)``
        adds the trial's resolved configuration to the parameters it logs."""
        if not self.backends:  # nothing tracked: not even the integrations' import
            return []
        from plcql_ray.tracking_tune import MlflowCallback, WandbCallback

        self.env()
        out: list = []
        if "mlflow" in self.backends:
            out.append(
                MlflowCallback(
                    resolve,
                    tracking_uri=self.uri,
                    experiment_name=self.project,
                    tags={"plcql_ray.group": group},
                    save_artifact=True,
                )
            )
        if "wandb" in self.backends:
            out.append(WandbCallback(resolve, project=self.project, group=group))
        return out

    # -- one run driven from this process ----------------------------------------------
    def start(
        self,
        name: str,
        config: Mapping[str, Any],
        directory: Path,
        group: str | None = None,
        resume: bool = False,
    ) -> Tracked:
        """A tracked run in every backend; with ``resume`` the one whose ids
        ``directory/tracking.json`` holds continues."""
        ids_path = Path(directory) / IDS_FILE
        ids: dict[str, str] = {}
        if resume and ids_path.exists():
            ids = json.loads(ids_path.read_text())
        sinks: list[_Sink] = []
        for b in self.backends:
            sink = (_MlflowSink if b == "mlflow" else _WandbSink)(
                self, name, config, Path(directory), group, ids.get(b)
            )
            sinks.append(sink)
            ids[b] = sink.run_id
        if sinks:
            ids_path.write_text(json.dumps(ids, indent=1) + "\n")
        return Tracked(sinks)


def flatten(d: Mapping[str, Any], prefix: str = "", sep: str = ".") -> dict[str, Any]:
    """Nested mappings as dotted keys (lists and other values as they are)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{sep}{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten(v, key, sep))
        else:
            out[key] = v
    return out


def numeric(row: Mapping[str, Any]) -> dict[str, float]:
    """The finite numbers of a metrics row (booleans, strings and lists dropped)."""
    return {
        k: float(v)
        for k, v in flatten(row, sep="/").items()
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    }


class _Sink:
    run_id: str

    def log(self, metrics: dict[str, float], step: int) -> None: ...

    def files(self, paths: list[Path]) -> None: ...

    def finish(self, status: str) -> None: ...


@dataclass
class Tracked:
    """A tracked run in one or more backends (none: every call is a no-op)."""

    sinks: list[_Sink] = field(default_factory=list)

    def log(self, row: Mapping[str, Any], step: int) -> None:
        metrics = numeric(row)
        for s in self.sinks:
            s.log(metrics, int(step))

    def files(self, paths: Iterable[Path]) -> None:
        present = [Path(p) for p in paths if Path(p).is_file()]
        for s in self.sinks:
            s.files(present)

    def finish(self, status: str = "FINISHED") -> None:
        """``FINISHED``, ``FAILED`` or ``KILLED`` (stopped by a signal)."""
        for s in self.sinks:
            s.finish(status)
        self.sinks = []


class _MlflowSink(_Sink):
    """Through ``MlflowClient`` with an explicit run id (no process-wide active run)."""

    _MAX_VALUE = 6000  # MLflow's limit on a parameter value

    def __init__(self, t: Tracking, name, config, directory, group, run_id):
        from mlflow.entities import Param
        from mlflow.tracking import MlflowClient

        self.client = MlflowClient(tracking_uri=t.uri)
        if run_id is not None:
            self.run_id = run_id
            self.client.update_run(run_id, status="RUNNING")
            return
        exp = self.client.get_experiment_by_name(t.project)
        exp_id = exp.experiment_id if exp is not None else self.client.create_experiment(t.project)
        tags = {"plcql_ray.output": str(directory)}
        if group:
            tags["plcql_ray.group"] = group
        self.run_id = self.client.create_run(exp_id, run_name=name, tags=tags).info.run_id
        params = [
            Param(
                k,
                json.dumps(v, default=str)[: self._MAX_VALUE]
                if not isinstance(v, str)
                else v[: self._MAX_VALUE],
            )
            for k, v in flatten(config).items()
        ]
        for i in range(0, len(params), 100):  # MLflow takes at most 100 per batch
            self.client.log_batch(self.run_id, params=params[i : i + 100])

    def log(self, metrics, step):
        from mlflow.entities import Metric

        ts = int(time.time() * 1000)
        ms = [Metric(k, v, ts, step) for k, v in metrics.items()]
        for i in range(0, len(ms), 1000):
            self.client.log_batch(self.run_id, metrics=ms[i : i + 1000])

    def files(self, paths):
        for p in paths:
            self.client.log_artifact(self.run_id, str(p))

    def finish(self, status):
        self.client.set_terminated(self.run_id, status=status)


class _WandbSink(_Sink):
    """A W&B run (online, or offline under ``WANDB_MODE=offline``)."""

    _STATUS = {"FINISHED": 0, "FAILED": 1, "KILLED": 130}

    def __init__(self, t: Tracking, name, config, directory, group, run_id):
        import wandb

        self.directory = directory
        self.run = wandb.init(
            project=t.project,
            name=name,
            group=group,
            config=dict(config),
            id=run_id,
            resume="allow",
            dir=os.environ.get("WANDB_DIR") or str(directory),
            reinit="create_new",
        )
        self.run_id = self.run.id

    def log(self, metrics, step):
        self.run.log(metrics, step=step)

    def files(self, paths):
        for p in paths:
            self.run.save(str(p), base_path=str(p.parent), policy="now")

    def finish(self, status):
        self.run.finish(exit_code=self._STATUS.get(status, 1))


def add_track_arguments(p) -> None:
    """``--track``, ``--track-project``, ``--track-uri`` (train, tune, experiments)."""
    p.add_argument(
        "--track",
        action="append",
        choices=BACKENDS,
        metavar="{mlflow,wandb}",
        help="also log to MLflow or Weights & Biases (repeatable; YAML: track:)",
    )
    p.add_argument(
        "--track-project", help=f"MLflow experiment / W&B project (default {DEFAULT_PROJECT})"
    )
    p.add_argument(
        "--track-uri",
        help="MLflow tracking URI (default $MLFLOW_TRACKING_URI, else MLflow's own default)",
    )
