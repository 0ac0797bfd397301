"""Ray Tune's MLflow and W&B logger callbacks, each adding a trial's resolved
configuration to what it logs (module-level: Tune pickles its callbacks with the run's
state, for ``--resume``)."""

from __future__ import annotations

from collections.abc import Callable

from ray.air.integrations.mlflow import MLflowLoggerCallback
from ray.air.integrations.wandb import WandbLoggerCallback


class MlflowCallback(MLflowLoggerCallback):
    """One MLflow run per trial: its config (and ``resolved.*``) as parameters, every
    result as metrics, the trial's files (``result.json``, ``params.json``, ...) as
    artifacts at its end."""

    def __init__(self, resolve: Callable[[dict], dict] | None = None, **kwargs):
        super().__init__(**kwargs)
        self.resolve = resolve

    def log_trial_start(self, trial):
        super().log_trial_start(trial)
        if self.resolve is not None:
            self.mlflow_util.log_params(
                run_id=self._trial_runs[trial],
                params_to_log={"resolved": self.resolve(trial.config)},
            )


class WandbCallback(WandbLoggerCallback):
    """One W&B run per trial (grouped by the experiment), its config with ``resolved``."""

    def __init__(self, resolve: Callable[[dict], dict] | None = None, **kwargs):
        super().__init__(**kwargs)
        self.resolve = resolve

    def _start_logging_actor(self, trial, exclude_results, **kwargs):
        if self.resolve is not None:
            kwargs["config"] = {**kwargs.get("config", {}), "resolved": self.resolve(trial.config)}
        super()._start_logging_actor(trial, exclude_results, **kwargs)
