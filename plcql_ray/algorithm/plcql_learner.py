"""Names shared by the PLCQL learner and algorithm (metric keys; the optimisers are
named by ``core.update.optimizer_groups``)."""

# metrics logged by the learner (prefixes as in core.UpdateResult.metrics)
PERF_UPDATES_PER_S = "perf/updates_per_s"
PERF_UPDATE_MS = "perf/learner_ms_per_update"
PERF_DATA_WAIT_FRAC = "perf/data_wait_frac"
NUM_UPDATES = "num_updates"
PERF_PENALTY_BF16 = "perf/penalty_bf16"  # 1 where the penalty runs in bf16
PERF_COMPILED = "perf/compiled"  # 1 where the penalty is torch.compiled
PERF_COMPILE_S = "perf/compile_s"  # seconds spent compiling (before training, not in a rate)
PERF_SPEED_SETUP_S = "perf/speed_setup_s"  # seconds resolving speed settings (incl. compiling)
