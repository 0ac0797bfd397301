"""Configuration of one PLCQL learner: every field documented, validated up front."""

from __future__ import annotations

import difflib
import functools
import re
from collections.abc import Iterable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from plcql_ray.core.methods import METHODS, VARIANTS
from plcql_ray.core.variants import Variant


class ConfigError(ValueError):
    """An invalid or unsupported configuration (raised before any training starts)."""


class _DefaultFloat(float):
    """A field's declared default (a float), which a variant's own setting replaces."""


class _DefaultInt(int):
    """A field's declared default (an int), which a variant's own setting replaces."""


def _variant_default(value: float | int) -> float | int:
    """Mark ``value`` as the field's default for the methods without a setting of their
    own (``Variant.settings``: ma-td3bc's published TD3+BC settings, OMAR's, ...). A value
    given explicitly, even an equal one, is never replaced."""
    return _DefaultInt(value) if isinstance(value, int) else _DefaultFloat(value)


@dataclass(frozen=True)
class CoreConfig:
    """Hyper-parameters of the PLCQL update (docs/algorithm.md). Defaults: MPE spread (CFCQL)."""

    # --- which algorithm ---
    variant: str = "plcql"  # the method (core/methods.py): plcql, plcql-w1, fixed-k,
    # k-n, spacql, cfcql, and the baselines macql, omar, awac, iql, ma-td3bc, ma-td3bc-cfcql, bc
    k: int | None = None  # fixed-k only: agents replaced per transition (1..n)
    ensemble_size: int | None = None  # Q members E; None -> 10 (2 for cfcql, its twin Q)
    # --- networks ---
    critic_hidden: tuple[int, ...] = (64, 64)  # Q-ensemble hidden widths
    actor_hidden: tuple[int, ...] = (64, 64)  # per-agent actor hidden widths
    par_hidden: tuple[int, ...] = (64, 64)  # PAR policy and value baseline hidden widths
    share_actor: bool = False  # one actor for all agents with an agent-id input
    # --- TD learning ---
    gamma: float = 0.95  # discount
    tau: float = _variant_default(0.01)  # Polyak rate of target critic and target actors
    # Adam learning rate of the Q ensemble (CFCQL: 0.01 on spread)
    critic_lr: float = _variant_default(1e-3)
    # Adam learning rate of the actors (CFCQL: 0.01 on spread)
    actor_lr: float = _variant_default(1e-3)
    # target-policy smoothing sigma (fraction of half-range)
    target_noise: float = _variant_default(0.05)
    target_noise_clip: float = _variant_default(0.1)  # clip of that noise (same units)
    # critic updates per actor update (CFCQL's ca_ratio: a round)
    policy_delay: int = _variant_default(5)
    target_update: str = "with-actor"  # critic targets move "with-actor" (CFCQL) or "every-step"
    # actor regulariser: weight x sum_i mean(tanh output_i^2) (CFCQL)
    actor_reg: float = _variant_default(1e-3)
    actor_reg_on: str = "tanh"  # "tanh": CFCQL's (bounded); "pre-tanh": unbounded, no saturation
    actor_entropy: float = 0.01  # discrete actors: entropy bonus beta
    # behaviour-regularised actor (not the paper's; TD3+BC's form with alpha = 1 / actor_bc):
    # 0 is Algorithm 1's actor; > 0 minimises -Q_1 / mean|Q_1| + actor_bc x the squared
    # distance to the data's actions on the tanh scale (discrete: their NLL)
    # None: the variant's (0 for all but ma-td3bc, whose 0.4 is TD3+BC's alpha 2.5)
    actor_bc: float | None = None
    # each Q member's TD loss over its own Bernoulli(p) share of the batch's rows (a
    # bootstrapped ensemble, not the paper's; 0: every member on every row, Algorithm 1)
    critic_bootstrap: float = 0.0
    # clip critic (ensemble) and each actor's grad norm
    max_grad_norm: float | None = _variant_default(0.5)
    # --- data and inputs ---
    # "dataset": fixed mean/std of states, obs, actions; "batch": the critic normalises
    # each call's rows with their own statistics (CFCQL's input BatchNorm in training
    # mode), actors and PAR policy with the dataset's; "none"
    input_norm: str = "dataset"
    reward_scale: float | None = None  # training reward x this; None: the task's CFCQL scale
    state_source: str | None = None  # critic state "obs" (concatenated) or "env"; None: task's
    # --- counterfactual conservative penalty (CFCQL) ---
    alpha: float = 1.0  # weight of the penalty xi_c
    cql_samples: int = 10  # M samples per agent and sampling scheme (continuous)
    cql_sampling: str = "uniform"  # "uniform" (MPE) or "uniform+policy" (MaMuJoCo, 3M samples)
    cql_policy_noise: float = 0.2  # std of the Gaussian around policy samples (uniform+policy)
    penalty_form: str = "logsumexp"  # "logsumexp" (CFCQL) or "expectation" (eq. 5)
    lse_temperature: float = 1.0  # temperature of the logsumexp
    cf_weights: tuple[float, ...] | None = None  # lambda_i per agent; None -> uniform 1/n
    # --- the baselines' own fields (core/baselines.py) ---
    # omar: weight of the imitation of the best action found (zeroth-order search) in the
    # actor loss, 1 - omar_coe on -Q_1 (OMAR's per-task table: 1.0 on spread, every quality)
    omar_coe: float = 1.0
    omar_iters: int = 3  # omar: rounds of the search (sample, reweight, refit)
    omar_samples: int = 10  # omar: actions sampled per agent and transition in each round
    omar_sigma: float = 2.0  # omar: the search's first standard deviation (tanh scale)
    awr_beta: float = 3.0  # awac, iql: inverse temperature of the advantage weights exp(beta A)
    iql_expectile: float = 0.7  # iql: the expectile of Q that V(s) fits (0.5: the mean)
    maicq_hidden: tuple[int, ...] = (256, 256)  # maicq: the agents' utility network (ICQ's)
    mixer_embed: int = 32  # maicq: the QMIX mixer's width (ICQ's)
    # maicq: temperature of the implicit constraint's batch softmax in the critic's target,
    # weights exp(Q_tot'(s', a') / beta) (ICQ's)
    maicq_critic_beta: float = 1000.0
    maicq_actor_beta: float = 0.1  # maicq: the same in the actors' weights exp(A_i / beta)
    maicq_target_every: int = 600  # maicq: critic steps between hard target copies
    # --- PAR policy (contextual bandit, PPO) ---
    temperature: float = 1.0  # T in w = sigmoid(-u_Q T) + 0.5 (CQL's LSE one: lse_temperature)
    bandit_reward: str = "paper"  # "paper": w Q_1; "sign-aware": Q_1 - |Q_1| (1 - w);
    # "lower-confidence": mean_E Q - lcb_beta x std_E Q; "coverage-priced": mean_E Q -
    # coverage_price x the joint action's distance from the data (docs/par-testbed.md)
    lcb_beta: float = 30.0  # lower-confidence only: ensemble standard deviations subtracted
    coverage_price: float = 0.1  # coverage-priced only: value per unit of relative novelty
    # updates before the PAR policy's first PPO step (pi_par stays at its near-uniform
    # start meanwhile); None: 0, or 750 under coverage-priced, whose coverage model must
    # learn the data before its novelty means anything
    par_warmup: int | None = None
    # the k each target draws during the warm-up: 0, pi_par's near-uniform start (every k
    # alike); K > 0, k = K for every transition (1: the pessimistic target, no joint
    # deviation off the data before the coverage model can price it)
    par_warmup_k: int = 0
    # pi_par's start: the share of k = 1, the rest spread evenly over k = 2..n (0: close to
    # uniform over k, Algorithm 1's), so the first draws after the warm-up stay near the data
    par_start_k1: float = 0.0
    # which agents a'(k) replaces: "uniform" (Algorithm 1: a uniformly random k-subset) or
    # "scored" (not the paper's: the PAR policy also scores the agents and the subset is a
    # Plackett-Luce draw of k of them, trained by the same PPO step; docs/par-testbed.md)
    par_agents: str = "uniform"
    # scored only: weight of the agent scores' variance (mean over the batch) in the PAR
    # loss, which holds the draw near uniform in states where the reward does not tell
    # the agents apart (without it, what one state teaches leaks into the others)
    par_score_reg: float = 0.1
    par_lr: float = 3e-4  # Adam learning rate of PAR policy and value baseline
    ppo_clip: float = 0.2  # PPO clip epsilon
    ppo_epochs: int = 4  # PPO passes over each batch
    par_entropy: float = 0.0  # entropy bonus of the PAR policy
    normalize_advantage: bool = True  # batch-normalise the bandit advantage
    # amortising the PAR step (not the paper's; 1 and 0 are Algorithm 1's): the PPO step
    # after every par_every-th critic update (counted from the warm-up's end), on par_rows
    # rows of the batch drawn at random without replacement (0: every row)
    par_every: int = 1
    par_rows: int = 0  # see par_every
    # --- performance knobs (no effect on the math) ---
    penalty_agents: str | int = "all"  # penalty over every agent, or m sampled per transition
    actor_agents: str | int = "all"  # actor loss over every agent, or m sampled per transition
    penalty_chunk: int = 0  # transitions per penalty chunk; 0 -> auto (CPU: cache-sized)
    penalty_precision: str = "float32"  # "auto" (bf16 where native and faster), float32, bfloat16
    compile: bool | str = False  # torch.compile the penalty: true, false or "auto" (where faster)
    # "fast": the speed package's path (core/speed); "plain": Algorithm 1 stated plainly on
    # autograd (core/algorithm.py), the specification: the same math, slower
    implementation: str = "fast"

    def __post_init__(self) -> None:
        """Fields left at their declared default take the variant's own setting where it
        has one (``Variant.settings``), else that default."""
        own = dict(METHODS[self.variant].settings) if self.variant in METHODS else {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, _DefaultFloat | _DefaultInt):
                plain = float(v) if isinstance(v, float) else int(v)
                object.__setattr__(self, f.name, own.get(f.name, plain))

    # ---- derived ----------------------------------------------------------------------
    @property
    def method(self) -> Variant:
        """The variant's method object (``core.variants.METHODS``)."""
        return METHODS[self.variant]

    @property
    def ensemble(self) -> int:
        if self.ensemble_size is not None:
            return self.ensemble_size
        return self.method.default_ensemble

    @property
    def uses_par_policy(self) -> bool:
        return self.method.par_policy

    @property
    def par_warmup_updates(self) -> int:
        """``par_warmup`` resolved: 0 for the paper's reward forms, 750 for coverage-priced
        (chosen on the PAR testbed; docs/par-testbed.md gives it on fresh seeds too)."""
        if self.par_warmup is not None:
            return int(self.par_warmup)
        return 750 if self.bandit_reward == "coverage-priced" else 0

    @property
    def uses_coverage_model(self) -> bool:
        """Whether the learner trains a ``CoverageModel`` (the coverage-priced reward)."""
        return self.uses_par_policy and self.bandit_reward == "coverage-priced"

    @property
    def effective_actor_bc(self) -> float:
        """The actor's behaviour-cloning weight (``actor_bc``, or the variant's)."""
        return self.method.actor_bc if self.actor_bc is None else float(self.actor_bc)

    @property
    def effective_alpha(self) -> float:
        """alpha where the variant has the conservative penalty, else 0."""
        return self.alpha if self.method.penalty else 0.0

    def validate(self, n_agents: int | None = None, discrete: bool | None = None) -> CoreConfig:
        """Raise ``ConfigError`` naming the field; return self for chaining."""
        self._check_method(n_agents, discrete)
        self._check_training()
        self._check_penalty_and_speed(n_agents)
        return self

    def _check_method(self, n_agents: int | None, discrete: bool | None) -> None:
        """The choices among named options, the variant, k and the ensemble."""
        choices = {
            "target_update": ("with-actor", "every-step"),
            "actor_reg_on": ("tanh", "pre-tanh"),
            "input_norm": ("dataset", "batch", "none"),
            "bandit_reward": ("paper", "sign-aware", "lower-confidence", "coverage-priced"),
            "par_agents": ("uniform", "scored"),
            "implementation": ("fast", "plain"),
            "state_source": (None, "obs", "env"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name}: expected one of {allowed}, got {getattr(self, name)!r}")
        if self.max_grad_norm is not None and self.max_grad_norm <= 0:
            raise ConfigError(f"max_grad_norm: must be > 0 or null (off), got {self.max_grad_norm}")
        if self.reward_scale is not None and not self.reward_scale > 0:
            raise ConfigError(f"reward_scale: must be > 0, got {self.reward_scale}")
        if discrete and self.penalty_form == "expectation":
            raise ConfigError(
                "penalty_form: 'expectation' is defined for continuous actions "
                "(samples from the actors); discrete tasks use the exact "
                "'logsumexp' over legal actions"
            )
        if self.variant not in VARIANTS:
            raise ConfigError(f"variant: unknown {self.variant!r}; expected one of {VARIANTS}")
        if self.method.uses_k:
            if self.k is None:
                raise ConfigError("k: variant 'fixed-k' needs k (agents replaced, 1..n)")
            if self.k < 1 or (n_agents is not None and self.k > n_agents):
                raise ConfigError(f"k: must be within 1..n (n = {n_agents}), got {self.k}")
        elif self.k is not None:
            raise ConfigError(f"k: only used by variant 'fixed-k', not {self.variant!r}")
        if not 0.0 <= self.par_start_k1 < 1.0:
            raise ConfigError(f"par_start_k1: must be within [0, 1), got {self.par_start_k1}")
        if self.par_warmup_k < 0 or (n_agents is not None and self.par_warmup_k > n_agents):
            raise ConfigError(
                f"par_warmup_k: expected 0 (pi_par's draw) or a k within 1..n (n = "
                f"{n_agents}), got {self.par_warmup_k}"
            )
        for problem in self.method.problems(self):
            raise ConfigError(problem)
        kinds = self.method.action_kinds
        if discrete is not None and ("discrete" if discrete else "continuous") not in kinds:
            raise ConfigError(
                f"variant: {self.variant!r} is defined for {' and '.join(kinds)} actions "
                f"only; this task's are {'discrete' if discrete else 'continuous'}"
            )
        if self.ensemble < 1:
            raise ConfigError(f"ensemble_size: must be >= 1, got {self.ensemble}")
        if self.ensemble < self.method.min_ensemble:
            raise ConfigError(
                f"ensemble_size: variant {self.variant!r} needs E >= {self.method.min_ensemble} "
                f"(its uncertainty is the ensemble's standard deviation), got {self.ensemble}"
            )

    def _check_training(self) -> None:
        """The TD, actor and PAR policy fields."""
        if not 0.0 <= self.critic_bootstrap < 1.0:
            raise ConfigError(
                f"critic_bootstrap: expected a row share in [0, 1) (0: off), "
                f"got {self.critic_bootstrap}"
            )
        if self.par_agents == "scored" and not self.uses_par_policy:
            raise ConfigError(
                "par_agents scored: needs a learned PAR policy (variant plcql "
                f"or one with par_policy), got variant {self.variant!r}"
            )
        if not self.par_score_reg >= 0:
            raise ConfigError(f"par_score_reg: must be >= 0, got {self.par_score_reg}")
        if self.lcb_beta < 0:
            raise ConfigError(f"lcb_beta: must be >= 0, got {self.lcb_beta}")
        if self.par_warmup is not None and self.par_warmup < 0:
            raise ConfigError(f"par_warmup: must be >= 0 updates or null, got {self.par_warmup}")
        if not self.coverage_price >= 0:
            raise ConfigError(f"coverage_price: must be >= 0, got {self.coverage_price}")
        if self.bandit_reward == "lower-confidence" and self.ensemble < 2 and self.uses_par_policy:
            raise ConfigError(
                "bandit_reward lower-confidence: needs an ensemble "
                f"(ensemble_size >= 2), got {self.ensemble}"
            )
        if not 0.0 <= self.omar_coe <= 1.0:
            raise ConfigError(f"omar_coe: must be within [0, 1], got {self.omar_coe}")
        for name in ("omar_iters", "omar_samples"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.iql_expectile < 1.0:
            raise ConfigError(f"iql_expectile: must be within (0, 1), got {self.iql_expectile}")
        for name in ("mixer_embed", "maicq_target_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if not self.maicq_hidden or min(self.maicq_hidden) < 1:
            raise ConfigError(f"maicq_hidden: expected widths >= 1, got {self.maicq_hidden!r}")
        for name in ("omar_sigma", "awr_beta", "maicq_critic_beta", "maicq_actor_beta"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.temperature <= 0:
            raise ConfigError(f"temperature: must be > 0, got {self.temperature}")
        for name in ("gamma", "tau"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"{name}: must be within [0, 1], got {v}")
        for name in ("critic_lr", "actor_lr", "par_lr"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.alpha < 0:
            raise ConfigError(f"alpha: must be >= 0, got {self.alpha}")
        if self.actor_bc is not None and not self.actor_bc >= 0:  # NaN fails too
            raise ConfigError(f"actor_bc: must be >= 0 (0: the paper's actor), got {self.actor_bc}")

    def _check_penalty_and_speed(self, n_agents: int | None) -> None:
        """The penalty's fields, the network sizes and the speed settings."""
        if self.cql_samples < 1:
            raise ConfigError(f"cql_samples: must be >= 1, got {self.cql_samples}")
        if self.cql_sampling not in ("uniform", "uniform+policy"):
            raise ConfigError(
                f"cql_sampling: expected 'uniform' or 'uniform+policy', got {self.cql_sampling!r}"
            )
        if self.penalty_form not in ("logsumexp", "expectation"):
            raise ConfigError(
                f"penalty_form: expected 'logsumexp' or 'expectation', got {self.penalty_form!r}"
            )
        if self.par_every < 1:
            raise ConfigError(f"par_every: must be >= 1 (1: every update), got {self.par_every}")
        if self.par_rows < 0:
            raise ConfigError(f"par_rows: must be >= 0 (0: every row), got {self.par_rows}")
        if self.policy_delay < 1 or self.ppo_epochs < 1:
            raise ConfigError("policy_delay and ppo_epochs must be >= 1")
        if not 0 < self.ppo_clip < 1:
            raise ConfigError(f"ppo_clip: must be within (0, 1), got {self.ppo_clip}")
        if self.lse_temperature <= 0:
            raise ConfigError(f"lse_temperature: must be > 0, got {self.lse_temperature}")
        if self.cf_weights is not None:
            if n_agents is not None and len(self.cf_weights) != n_agents:
                raise ConfigError(
                    f"cf_weights: expected {n_agents} weights (one per agent), "
                    f"got {len(self.cf_weights)}"
                )
            if any(w < 0 for w in self.cf_weights):
                raise ConfigError("cf_weights: weights must be >= 0")
        if not self.critic_hidden or not self.actor_hidden or not self.par_hidden:
            raise ConfigError("hidden sizes must list at least one layer")
        if self.penalty_precision not in ("auto", "float32", "bfloat16"):
            raise ConfigError(
                f"penalty_precision: expected 'auto', 'float32' or 'bfloat16', "
                f"got {self.penalty_precision!r}"
            )
        if (
            self.compile not in (True, False, "auto")
            or isinstance(self.compile, int)
            and not isinstance(self.compile, bool)
        ):
            raise ConfigError(f"compile: expected true, false or 'auto', got {self.compile!r}")
        if self.penalty_chunk < 0:
            raise ConfigError(f"penalty_chunk: must be >= 0, got {self.penalty_chunk}")
        for name in ("penalty_agents", "actor_agents"):
            v = getattr(self, name)
            if v == "all":
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{name}: expected 'all' or a number of agents >= 1, got {v!r}")
            if n_agents is not None and v > n_agents:
                raise ConfigError(f"{name}: {v} sampled agents, but the task has {n_agents}")

    def sampled_agents(self, name: str, n_agents: int) -> int | None:
        """m for a sampled estimator (``penalty_agents``/``actor_agents``), None for the
        exact term (also when m = n: sampling every agent is the exact term)."""
        v = getattr(self, name)
        return None if v == "all" or v >= n_agents else int(v)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CoreConfig:
        check_fields(d, "config")
        kw = dict(d)
        for name in ("critic_hidden", "actor_hidden", "par_hidden", "maicq_hidden", "cf_weights"):
            if kw.get(name) is not None:
                kw[name] = tuple(kw[name])
        return cls(**kw)

    def replace(self, **kw: Any) -> CoreConfig:
        return replace(self, **kw)


def check_fields(names: Iterable[str], where: str) -> None:
    """Raise ``ConfigError`` naming ``where`` for any name that is not a ``CoreConfig``
    field, with the nearest field names: the one check of a field name (``--set``, YAML
    ``training:`` blocks, ``PLCQLConfig.training``, checkpoints)."""
    known = [f.name for f in fields(CoreConfig)]
    unknown = sorted(set(names) - set(known))
    if unknown:
        hints = [
            f"{u!r} (did you mean {close[0]!r}?)"
            if (close := difflib.get_close_matches(u, known, n=1))
            else repr(u)
            for u in unknown
        ]
        raise ConfigError(
            f"{where}: unknown field(s) {', '.join(hints)}; known: {', '.join(known)}"
        )


@functools.cache
def field_docs() -> dict[str, str]:
    """Each ``CoreConfig`` field's documentation, read from the comments on and around its
    line in this file's source: its trailing comment, continued by the comment lines
    below it when the next field has a trailing comment of its own; a field without a
    trailing comment takes the comment lines above it. Section headers (``# --- ... ---``)
    are not documentation."""
    import inspect

    names = {f.name for f in fields(CoreConfig)}
    docs: dict[str, str] = {}
    block: list[str] = []  # comment lines since the last field line
    last: str | None = None  # the previous field, where it had a trailing comment
    for line in inspect.getsource(CoreConfig).splitlines():
        text = line.strip()
        head = re.match(r"(\w+)\s*:", text)
        if head and head.group(1) in names:
            trailing = text.split("  # ", 1)[1] if "  # " in text else ""
            if trailing and last is not None and block:  # the block continued ``last``
                docs[last] = " ".join([docs[last], *block])
            docs[head.group(1)] = trailing or " ".join(block)
            block, last = [], head.group(1) if trailing else None
        elif text.startswith("# ---") or not text.startswith("#"):
            if last is not None and block:
                docs[last] = " ".join([docs[last], *block])
            block, last = [], None
        else:
            block.append(text.lstrip("# "))
    return docs


def variant_settings() -> dict[str, dict[str, Any]]:
    """{field: {variant: its own setting}} for the fields some methods set themselves."""
    out: dict[str, dict[str, Any]] = {}
    for name, method in METHODS.items():
        for field_name, value in method.settings:
            out.setdefault(field_name, {})[name] = value
    return out


def field_listing(fmt: str = "markdown", indent: str = "") -> str:
    """Every ``CoreConfig`` field with its default and ``field_docs``: a Markdown table
    (docs/configuration.md) or indented text (``PLCQLConfig.training``'s docstring)."""
    import textwrap

    docs, out = dict(field_docs()), []
    for name, own in variant_settings().items():  # the methods that set a field themselves
        docs[name] += "; the methods' own: " + ", ".join(f"{v} {x!r}" for v, x in own.items())
    if fmt == "markdown":
        out += ["| field | default | meaning |", "|---|---|---|"]
    for f in fields(CoreConfig):
        default = "null" if f.default is None else repr(f.default)
        if fmt == "markdown":
            out.append(f"| `{f.name}` | `{default}` | {docs[f.name].replace('|', '/')} |")
        else:
            out.append(f"{indent}{f.name} ({default}):")
            out += textwrap.wrap(
                docs[f.name],
                88 - 2 * len(indent),
                initial_indent=2 * indent,
                subsequent_indent=2 * indent,
            )
    return "\n".join(out)


def read_yaml_mapping(
    path, where: str, missing: str = "no such file", known: list[str] | None = None
) -> dict[str, Any]:
    """A YAML file whose top level is a mapping (settings, sweeps, experiments); every
    error names ``where``. ``known``: the keys allowed at the top level, in the order the
    message lists them."""
    import yaml

    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{where}: {missing}")
    try:
        y = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{where}: not valid YAML ({e})") from None
    if not isinstance(y, dict):
        raise ConfigError(f"{where}: expected a mapping at the top level")
    if known is not None:
        unknown = sorted(set(y) - set(known))
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {known}")
    return y
