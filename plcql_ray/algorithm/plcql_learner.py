"""Names shared by the PLCQL learner and algorithm (metric keys, optimizers)."""

OPTIMIZER_CRITIC = "critic"
OPTIMIZER_ACTOR = "actor"
OPTIMIZER_PAR = "par"

# metrics logged by the learner (prefixes as in core.UpdateResult.metrics)
PERF_UPDATES_PER_S = "perf/updates_per_s"
PERF_UPDATE_MS = "perf/learner_ms_per_update"
PERF_DATA_WAIT_FRAC = "perf/data_wait_frac"
NUM_UPDATES = "num_updates"
