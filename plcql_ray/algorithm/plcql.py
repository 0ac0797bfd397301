"""PLCQL on RLlib's new API stack: ``PLCQLConfig`` and ``PLCQL``.

Layout follows ``rllib/algorithms/<algo>/`` (cf. IQL, CQL, MARWIL in ray 2.60):
the config's ``training()`` builder covers every core hyper-parameter, ``validate()``
fails fast with clear messages before Ray starts anything, and the algorithm's
``training_step`` drives the learners, which call ``plcql_ray.core.update``.
"""

from __future__ import annotations

import inspect
from dataclasses import asdict, fields, replace
from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.algorithms.algorithm import Algorithm
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig, NotProvided
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.utils.annotations import override
from ray.rllib.utils.checkpoints import Checkpointable
from ray.rllib.utils.metrics import LEARNER_RESULTS

from plcql_ray.core.config import ConfigError, CoreConfig, check_fields, field_listing
from plcql_ray.core.spec import AgentSpec
from plcql_ray.data.schema import DatasetCard, DatasetError
from plcql_ray.defaults import RUN_DEFAULTS

EVAL_RESULTS = "eval"  # the same prefix as train's metrics rows: eval/score_mean, ...
_CORE_FIELDS = tuple(f.name for f in fields(CoreConfig))
# the keyword arguments of RLlib's own AlgorithmConfig.training
_RLLIB_TRAINING = frozenset(inspect.signature(AlgorithmConfig.training).parameters) - {"self"}


class PLCQLConfig(AlgorithmConfig):
    """Configuration of a PLCQL run.

    >>> config = (PLCQLConfig()                                    # doctest: +SKIP
    ...           .dataset("~/.cache/plcql_ray/datasets/mpe-spread/random")
    ...           .training(variant="plcql", temperature=1.0, alpha=1.0)
    ...           .learners(num_learners=2))
    >>> algo = config.build_algo()                                  # doctest: +SKIP
    """

    def __init__(self, algo_class=None):
        super().__init__(algo_class=algo_class or PLCQL)
        # the declared defaults, so the variant's own settings apply where left alone
        for f in fields(CoreConfig):
            setattr(self, f.name, f.default)
        self.gamma = CoreConfig.gamma
        d = RUN_DEFAULTS  # the jobs' one table of run defaults
        self.train_batch_size_per_learner = d["batch_size"]
        # --- data ---
        self.dataset_path: str | None = None  # dataset directory or URI (s3://, gs://, ...)
        self.task: str | None = None  # expected task id; must match the dataset card
        self.updates_per_iteration = d["updates_per_iteration"]  # updates per train() call
        self.data_num_cpus = d["data_num_cpus"]  # CPUs per Ray Data read/pre-learner task
        # --- evaluation in the real environment ---
        self.eval_interval = 0  # evaluate every N train() iterations (0: only on request)
        self.eval_episodes = d["eval_episodes"]  # episodes per evaluation
        self.eval_workers = d["eval_workers"]  # parallel Ray workers for evaluation
        self.eval_num_cpus = d["eval_num_cpus"]  # CPUs per evaluation worker
        # base of the evaluation episodes' seeds; None: the training seed. A fixed value
        # plays every run (variant, training seed) on the same episodes.
        self.eval_seed: int | None = None
        self._card: DatasetCard | None = None
        self._is_online = False  # offline only: no env runners (evaluation is our own)

    # ---- builders -----------------------------------------------------------------------
    @override(AlgorithmConfig)
    def training(self, *, updates_per_iteration=NotProvided, **kwargs) -> PLCQLConfig:
        """PLCQL's hyper-parameters: any field of ``plcql_ray.core.config.CoreConfig`` by
        keyword (listed below, from its field documentation), RLlib's own ``training``
        arguments (``train_batch_size_per_learner``, ...), and ``updates_per_iteration``
        (PLCQL updates per learner per ``train()`` call). A name that is neither is a
        ``ConfigError`` naming the nearest field.

        Fields:
        """
        core = {k: v for k, v in kwargs.items() if k in _CORE_FIELDS}
        rest = {k: v for k, v in kwargs.items() if k not in _CORE_FIELDS}
        unknown = [k for k in rest if k not in _RLLIB_TRAINING]
        if unknown:
            check_fields(unknown, "PLCQLConfig.training")
        if "gamma" in core:  # RLlib keeps its own gamma as well
            rest["gamma"] = core["gamma"]
        super().training(**rest)
        for name, value in core.items():
            if value is not NotProvided:
                setattr(self, name, value)
        if updates_per_iteration is not NotProvided:
            self.updates_per_iteration = updates_per_iteration
        return self

    def dataset(
        self, path: str, *, task: str | None = None, data_num_cpus: float | None = None
    ) -> PLCQLConfig:
        """Train on the joint-transition dataset at ``path`` (local directory or URI)."""
        from plcql_ray.algorithm.offline_prelearner import PLCQLOfflineData

        self.dataset_path = str(path)
        self.task = task if task is not None else self.task
        if data_num_cpus is not None:
            self.data_num_cpus = data_num_cpus
        self._card = None
        self.offline_data(input_=[self.dataset_path])
        self.offline_data_class = PLCQLOfflineData
        return self

    def evaluation_plcql(
        self,
        *,
        interval: int | None = None,
        episodes: int | None = None,
        workers: int | None = None,
        num_cpus: float | None = None,
        seed: int | None = None,
    ) -> PLCQLConfig:
        """Evaluation of the decentralised actors in the task's real environment.

        ``seed``: the evaluation episodes' seeds start there (default: the training seed),
        so runs that share it are scored on the same episodes."""
        for name, v in (
            ("eval_interval", interval),
            ("eval_episodes", episodes),
            ("eval_workers", workers),
            ("eval_num_cpus", num_cpus),
            ("eval_seed", seed),
        ):
            if v is not None:
                setattr(self, name, v)
        return self

    # ---- derived --------------------------------------------------------------------------
    @property
    def dataset_card(self) -> DatasetCard:
        if self._card is None:
            if not self.dataset_path:
                raise ConfigError("dataset: no dataset given (PLCQLConfig().dataset(PATH))")
            from plcql_ray.data.reader import load_card

            self._card = load_card(self.dataset_path)
        return self._card

    def core_config(self) -> CoreConfig:
        """The core hyper-parameters, with the task's training defaults filled in where
        left None (``reward_scale``, ``state_source``: ``Task.training_defaults``)."""
        kw = {n: getattr(self, n) for n in _CORE_FIELDS}
        if (kw["reward_scale"] is None or kw["state_source"] is None) and self.dataset_path:
            from plcql_ray.envs.registry import task_training_defaults

            d = task_training_defaults(self.dataset_card.task)
            for name in ("reward_scale", "state_source"):
                if kw[name] is None:
                    kw[name] = d[name]
        return CoreConfig(**kw)

    def agent_spec(self) -> AgentSpec:
        """Sizes from the card; with ``state_source: obs`` the state is the learning
        agents' (padded) observations concatenated."""
        spec = AgentSpec.from_card(self.dataset_card)
        if self.core_config().state_source == "obs":
            spec = replace(spec, state_dim=spec.n_agents * spec.obs_dim)
        return spec

    def _spaces(self) -> tuple[gym.Space, gym.Space]:
        spec = self.agent_spec()
        obs = gym.spaces.Box(-np.inf, np.inf, (spec.n_agents, spec.obs_dim), np.float32)
        if spec.discrete:
            act = gym.spaces.MultiDiscrete(list(spec.num_actions))
        else:
            act = gym.spaces.Box(
                np.asarray(spec.low, np.float32),
                np.asarray(spec.high, np.float32),
                dtype=np.float32,
            )
        return obs, act

    @override(AlgorithmConfig)
    def get_default_learner_class(self):
        from plcql_ray.algorithm.torch.plcql_torch_learner import PLCQLTorchLearner

        return PLCQLTorchLearner

    @override(AlgorithmConfig)
    def get_default_rl_module_spec(self) -> RLModuleSpec:
        from plcql_ray.algorithm.torch.plcql_torch_rl_module import PLCQLTorchRLModule

        obs, act = self._spaces()
        return RLModuleSpec(
            module_class=PLCQLTorchRLModule,
            observation_space=obs,
            action_space=act,
            model_config={"spec": asdict(self.agent_spec()), "core": self.core_config().to_dict()},
        )

    def check(self) -> PLCQLConfig:
        """Everything ``validate()`` checks of our own, without RLlib's part: the dataset
        card, task/dataset agreement and the core hyper-parameters. Cheap; no Ray."""
        try:
            card = self.dataset_card
        except DatasetError as e:
            raise ConfigError(f"dataset: {e}") from None
        if self.task is not None and self.task != card.task:
            raise ConfigError(
                f"task: {self.task!r} does not match the dataset, whose card says task "
                f"{card.task!r} ({self.dataset_path})"
            )
        self.core_config().validate(card.n_agents, card.discrete)
        if self.train_batch_size_per_learner < 1:
            raise ConfigError("train_batch_size_per_learner: must be >= 1")
        if self.updates_per_iteration < 1:
            raise ConfigError("updates_per_iteration: must be >= 1")
        return self

    @override(AlgorithmConfig)
    def validate(self) -> None:
        self.check()
        if self.observation_space is None or self.action_space is None:
            obs, act = self._spaces()
            self.observation_space = self.observation_space or obs
            self.action_space = self.action_space or act
        super().validate()


def _values(results) -> list:
    """The learners' return values; a learner's error (RLlib hands it back as a value,
    e.g. ``ActorDiedError`` when its process is gone) is raised here instead."""
    out = []
    for r in results:
        if not r.ok:
            err = r.get()
            raise err if isinstance(err, BaseException) else RuntimeError(str(err))
        out.append(r.get())
    return out


PLCQLConfig.training.__doc__ = (
    inspect.cleandoc(PLCQLConfig.training.__doc__) + "\n" + field_listing("text", indent="    ")
)


class PLCQL(Algorithm):
    """PLCQL: a Q ensemble trained with a learned partial-action-replacement target."""

    @classmethod
    @override(Algorithm)
    def get_default_config(cls) -> PLCQLConfig:
        return PLCQLConfig()

    @classmethod
    @override(Algorithm)
    def default_resource_request(cls, config):
        """RLlib's bundles (main process, learners) plus one per evaluation worker (none
        when a single worker plays inline).

        Tune captures a trial's child tasks (the evaluation workers) in its placement
        group, so they need bundles of their own. Ray Data's read and pre-learner tasks
        are the exception: Ray Data schedules them with its own strategy, outside any
        placement group, so they need CPUs left free in the cluster (``plcql_ray.tune``
        sizes a local instance that way); reserving them here would only strand CPUs.
        """
        from ray.tune.execution.placement_groups import PlacementGroupFactory

        pgf = super().default_resource_request(config)
        cfg = (
            config
            if isinstance(config, AlgorithmConfig)
            else cls.get_default_config().update_from_dict(config)
        )
        # one worker plays inline in the algorithm's own process: no bundle of its own
        extra = [{"CPU": cfg.eval_num_cpus}] * cfg.eval_workers if cfg.eval_workers > 1 else []
        return PlacementGroupFactory(bundles=pgf.bundles + extra, strategy=pgf.strategy)

    @override(Algorithm)
    def setup(self, config) -> None:
        _ensure_ray(self.config)
        super().setup(config)
        self._last_eval = None
        self._eval_fresh = False  # the last evaluation played the current weights
        self.updates_next_iteration: int | None = None
        splits = self.offline_data.splits(max(1, self.config.num_learners))
        # "batch" normalises the critic per call, but the actors, the PAR policy and the
        # critic in eval mode use the dataset's statistics
        keys = (
            self.offline_data.stats_keys if self.config.input_norm in ("dataset", "batch") else ()
        )
        # one pass over the data: each learner loads its split and sums its rows' moments
        try:
            loaded = _values(
                self.learner_group.foreach_learner(
                    lambda learner, splits=splits, keys=keys: learner.load_data(splits, keys)
                )
            )
        except Exception as e:  # a bad row or an unreadable shard: the dataset's fault
            from plcql_ray.data.verify import read_failure

            bad = read_failure(e, self.offline_data.path, self.offline_data.card)
            if bad is None:
                raise
            raise bad from e
        self.rows_per_learner = [rows for rows, _ in loaded]
        if keys:
            # statistics of every learner's rows together (the whole dataset, less the few
            # rows an equal split of several learners drops), identical on every learner
            from plcql_ray.data.prelearn import moments_from_sums

            sums = [s for _, s in loaded]

            stats = moments_from_sums(sums)
            _values(
                self.learner_group.foreach_learner(
                    lambda learner, stats=stats: learner.set_input_stats(stats)
                )
            )
            self.input_stats = stats
        import ray

        self.learner_nodes = _values(
            self.learner_group.foreach_learner(
                lambda learner: ray.get_runtime_context().get_node_id()
            )
        )

    @override(Algorithm)
    def training_step(self) -> None:
        # `updates_next_iteration` lets a driver shorten one iteration (e.g. the last one
        # of a budget) without touching the frozen config
        n = self.updates_next_iteration or self.config.updates_per_iteration
        self.updates_next_iteration = None
        self._eval_fresh = False
        B = self.config.train_batch_size_per_learner
        results = self.learner_group.foreach_learner(
            lambda learner, n=n, B=B: learner.run_updates(n, B)
        )
        self.metrics.aggregate(_values(results), key=LEARNER_RESULTS)
        every = self.config.eval_interval
        if every and (self.iteration + 1) % every == 0:
            self.evaluate_actors()
        elif self._last_eval is not None:
            self._log_eval()  # keep the latest evaluation visible in every result

    @override(Algorithm)
    def restore_from_path(self, path, *args, **kwargs) -> None:
        """Restore learners (networks, targets, optimisers, RNG, counters) and counters.

        RLlib's version then syncs env runners; PLCQL has none (offline, own evaluation).
        State files are read as plain data only (``runstate.state_unpickling``): a file
        that would construct any other object is refused, naming it, so loading a
        checkpoint cannot run code. Remote learners do the same in their processes.
        """
        from plcql_ray.runstate import state_unpickling

        with state_unpickling(path):
            Checkpointable.restore_from_path(self, path, *args, **kwargs)

    def speed_settings(self) -> dict[str, Any]:
        """The penalty's resolved precision and compile setting, why, and the measured times
        (``plcql_ray.core.speed.SpeedChoice``, from the first learner; all learners agree)."""
        return _values(self.learner_group.foreach_learner(lambda learner: learner.speed_choice()))[
            0
        ]

    def actor_state(self) -> dict[str, Any]:
        return _values(self.learner_group.foreach_learner(lambda learner: learner.actor_state()))[0]

    def evaluate_actors(self, episodes: int | None = None):
        """Run the decentralised actors in the real environment; logs and returns the result."""
        from plcql_ray.evaluation import evaluate

        cfg = self.config
        res = evaluate(
            cfg.dataset_card.task,
            cfg.agent_spec(),
            cfg.core_config(),
            self.actor_state(),
            episodes or cfg.eval_episodes,
            cfg.eval_workers,
            seed=self.eval_seed(self.iteration + 1),
            card=cfg.dataset_card,
            num_cpus_per_worker=cfg.eval_num_cpus,
        )
        self._last_eval = res
        self._last_eval_iteration = self.iteration + 1
        self._eval_fresh = True
        self._log_eval()
        return res

    def eval_seed(self, iteration: int) -> int:
        """The seed of the evaluation after ``iteration`` train() calls: the evaluation
        seed (default the training seed) plus a step per iteration, the same for every
        variant and seed of a grid that shares ``eval_seed``."""
        cfg = self.config
        return (
            int(cfg.eval_seed if cfg.eval_seed is not None else cfg.seed or 0) + 100_003 * iteration
        )

    @override(Checkpointable)
    def save_to_path(self, path=None, *, state=None, filesystem=None, use_msgpack=False):
        """RLlib's checkpoint plus ``policy.json`` (``plcql_ray.policy``): what loading the
        actors without Ray or the dataset needs (the task, the agents' spaces, the actor
        settings, the reference returns, this checkpoint's evaluation)."""
        import json

        path = super().save_to_path(
            path, state=state, filesystem=filesystem, use_msgpack=use_msgpack
        )
        from plcql_ray.policy import POLICY_FILE, policy_record

        text = json.dumps(policy_record(self), indent=1, default=float) + "\n"
        if filesystem is None:
            from pathlib import Path

            Path(path, POLICY_FILE).write_text(text)
        else:
            with filesystem.open_output_stream(f"{path}/{POLICY_FILE}") as f:
                f.write(text.encode())
        return path

    def fresh_evaluation(self):
        """The evaluation this ``train()`` iteration ran (an ``EvalResult``), or None where
        it ran none (the latest one is still in the metrics, but not this iteration's)."""
        return self._last_eval if self._eval_fresh else None

    def _log_eval(self) -> None:
        res = self._last_eval
        for k in ("return_mean", "return_std", "score_mean", "score_std", "win_rate"):
            v = getattr(res, k)
            if v is not None:
                self.metrics.log_value((EVAL_RESULTS, k), v, window=1)
        if res.win_ci is not None:
            self.metrics.log_value((EVAL_RESULTS, "win_ci_low"), res.win_ci[0], window=1)
            self.metrics.log_value((EVAL_RESULTS, "win_ci_high"), res.win_ci[1], window=1)
        self.metrics.log_value((EVAL_RESULTS, "episodes"), res.episodes, window=1)
        # which train() iteration the numbers come from (they are the latest, not the best)
        self.metrics.log_value((EVAL_RESULTS, "iteration"), self._last_eval_iteration, window=1)


def _ensure_ray(cfg: PLCQLConfig) -> None:
    """Ray as the command line sets it up, for a driver that builds the algorithm from
    Python: a local instance sized for the learners, the evaluation workers and Ray
    Data's tasks, which run outside the learners (RLlib's own ``ray.init`` gives the
    physical cores only, and the data's file listing then waits for good for a CPU the
    learners hold). A Ray already running is checked instead: a clear error naming what
    is short. Inside a Tune trial the runner has sized the cluster already."""
    import math

    import ray

    from plcql_ray import ray_setup, runstate

    cpl = cfg.num_cpus_per_learner  # RLlib's "auto": one CPU, none beside a GPU
    cpl = (0.0 if cfg.num_gpus_per_learner else 1.0) if cpl == "auto" else float(cpl)
    s = {
        "num_learners": cfg.num_learners,
        "num_cpus_per_learner": cpl,
        "num_gpus_per_learner": cfg.num_gpus_per_learner,
    }
    if not ray.is_initialized():
        ray_setup.connect(local_cpus=math.ceil(cfg.num_learners * cpl) + cfg.eval_workers + 2)
    elif ray.get_runtime_context().get_actor_id() is not None:
        return  # a Tune trial (or another actor): its placement group was sized for it
    runstate.check_resources(s, [n["Resources"] for n in ray.nodes() if n.get("Alive")])
