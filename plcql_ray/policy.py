"""A trained policy outside the trainer: ``Policy.load(path)`` and ``policy.act(obs)``.

``path`` is a run directory (its newest intact checkpoint), one checkpoint directory, or
either on object storage (``s3://...``). What loading needs comes with every checkpoint
in ``policy.json`` (written beside RLlib's files when the checkpoint is saved): the task,
the agents' ids and spaces, the actor settings, the reference returns and this
checkpoint's evaluation; the weights, input normalisation included, are the RLModule's
own state file, read as plain data. Neither Ray nor the dataset is needed (or imported).

The same actors through RLlib::

    from ray.rllib.core.rl_module.rl_module import RLModule
    module = RLModule.from_checkpoint(f"{ckpt}/{policy.module_path}")
    module.forward_inference({"obs": torch.as_tensor(obs)[None]})["actions"]
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.spec import normalised_score as _normalised
from plcql_ray.runstate import CheckpointError, latest_intact, module_state, verify

POLICY_FILE = "policy.json"
POLICY_FORMAT = 1  # policy.json's layout; a newer one is refused, naming both
MODULE_PATH = "learner_group/learner/rl_module/default_policy"


class PolicyInputError(ValueError):
    """Observations (or legal-action masks) that do not fit the policy's agents."""


def policy_record(algo) -> dict[str, Any]:
    """What ``Policy.load`` needs, from a PLCQL Algorithm (written at each checkpoint)."""
    cfg = algo.config
    card = cfg.dataset_card
    ev = algo.fresh_evaluation()
    return {
        "format": POLICY_FORMAT,
        "task": card.task,
        "quality": card.quality,
        "agents": {
            "ids": list(card.agent_ids),
            "obs_sizes": list(card.obs_sizes),
            "fixed_ids": _fixed_ids(card.task),
            "action_kind": card.action_kind,
            "action_sizes": list(card.action_sizes),
            "action_low": card.action_low,
            "action_high": card.action_high,
            "num_actions": card.num_actions,
        },
        "spec": asdict(cfg.agent_spec()),
        "core": cfg.core_config().to_dict(),
        "reference_returns": dict(card.reference_returns),
        "dataset_return_mean": card.returns.get("mean"),
        "iteration": int(algo.iteration),
        "evaluation": {
            "seed_base": int(algo.eval_seed(0)),
            "episodes": cfg.eval_episodes,
            "workers": cfg.eval_workers,
        },
        # the evaluation of exactly these weights, where one was played
        "evaluated": None
        if ev is None
        else {
            "seed": ev.seed,
            "episodes": ev.episodes,
            "workers": ev.workers,
            "return_mean": ev.return_mean,
            "score_mean": ev.score_mean,
            "win_rate": ev.win_rate,
        },
        "module": MODULE_PATH,
    }


def _fixed_ids(task_id: str) -> list[str]:
    """The environment's agents the policy does not play (frozen opponents)."""
    from plcql_ray.envs import get_task, is_registered

    return list(get_task(task_id).opponent_ids or ()) if is_registered(task_id) else []


def _spec_of(d: Mapping[str, Any]) -> AgentSpec:
    d = dict(d)
    for k in ("low", "high"):
        d[k] = tuple(tuple(float(x) for x in row) for row in d.get(k, ()))
    for k in ("act_sizes", "num_actions"):
        d[k] = tuple(int(x) for x in d.get(k, ()))
    return AgentSpec(**d)


@dataclass(frozen=True)
class References:
    """The reference returns a normalised score needs (``normalised_score``, as a card)."""

    random: float | None
    expert: float | None

    def normalised_score(self, episode_return: float) -> float | None:
        return _normalised(episode_return, self.random, self.expert)


@dataclass
class Policy:
    """The decentralised actors of one checkpoint, with their input normalisation."""

    task: str
    quality: str
    agent_ids: tuple[str, ...]
    obs_sizes: tuple[int, ...]
    discrete: bool
    action_sizes: tuple[int, ...]
    spec: AgentSpec
    core: CoreConfig
    actor_state: dict[str, torch.Tensor]
    record: dict[str, Any] = field(repr=False)
    checkpoint: str = ""  # where it was loaded from
    references: References = field(default_factory=lambda: References(None, None))

    def __post_init__(self):
        from plcql_ray.evaluation import build_actors

        self.actors = build_actors(self.spec, self.core, self.actor_state)
        if not self.discrete:
            low, high, _ = self.spec.bounds()
            self.low, self.high = low.numpy(), high.numpy()

    # ---- loading --------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> Policy:
        """From a run directory (newest intact checkpoint), a checkpoint directory, or a
        URI of either. CheckpointError (one line) when there is nothing to load."""
        text = str(path)
        if "://" in text and not text.startswith("file://"):
            with tempfile.TemporaryDirectory(prefix="plcql-policy-") as tmp:
                local = _download(text, Path(tmp))
                policy = cls._from_local(local)
            policy.checkpoint = (
                text
                if local.name == Path(text.rstrip("/")).name
                else f"{text.rstrip('/')}/checkpoints/{local.name}"
            )
            return policy
        return cls._from_local(Path(text.removeprefix("file://")))

    @classmethod
    def _from_local(cls, path: Path) -> Policy:
        ckpt = checkpoint_of(path)
        rec_path = ckpt / POLICY_FILE
        if not rec_path.is_file():
            raise CheckpointError(
                f"{ckpt}: no {POLICY_FILE}; this checkpoint was written "
                "by a version of plcql_ray that did not record its policy "
                "(retrain, or resume it for one iteration to write one)"
            )
        try:
            rec = json.loads(rec_path.read_text())
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{rec_path}: not valid JSON ({e})") from None
        fmt = rec.get("format")
        if fmt != POLICY_FORMAT:
            raise CheckpointError(
                f"{rec_path}: policy format {fmt!r}; this version reads "
                f"format {POLICY_FORMAT} (use the plcql_ray that wrote it)"
            )
        flat = module_state(ckpt)
        prefix = next((k[: k.index("nets.actor.")] for k in flat if "nets.actor." in k), None)
        if prefix is None:
            raise CheckpointError(f"{ckpt}: the module state holds no actor weights")
        state = {
            k[len(prefix) + len("nets.actor.") :]: torch.as_tensor(np.asarray(v))
            for k, v in flat.items()
            if k.startswith(prefix + "nets.actor.")
        }
        ag = rec["agents"]
        refs = rec.get("reference_returns") or {}
        return cls(
            task=rec["task"],
            quality=rec["quality"],
            agent_ids=tuple(ag["ids"]),
            obs_sizes=tuple(ag["obs_sizes"]),
            discrete=ag["action_kind"] == "discrete",
            action_sizes=tuple(ag["action_sizes"]),
            spec=_spec_of(rec["spec"]),
            core=CoreConfig.from_dict(rec["core"]),
            actor_state=state,
            record=rec,
            checkpoint=str(ckpt),
            references=References(refs.get("random"), refs.get("expert")),
        )

    @property
    def n_agents(self) -> int:
        return len(self.agent_ids)

    @property
    def module_path(self) -> str:
        """The RLModule inside the checkpoint (``RLModule.from_checkpoint``)."""
        return self.record.get("module", MODULE_PATH)

    def normalised_score(self, episode_return: float) -> float | None:
        return self.references.normalised_score(episode_return)

    # ---- acting ---------------------------------------------------------------------
    def act(
        self,
        observations,
        deterministic: bool = True,
        legal=None,
        rng: np.random.Generator | None = None,
        noise: float = 0.1,
    ):
        """Actions for per-agent observations.

        ``observations``: a dict keyed by the environment's agent ids (each agent's own
        observation; the task's fixed opponents, if there, are left out), or an array
        ``(n, O)`` / ``(B, n, O)`` with ``O`` the widest agent's size (narrower agents
        zero-padded, as the dataset stores them).
        ``legal`` (discrete tasks): the legal-action masks, a dict of (K_i,) or an array
        (n, K) / (B, n, K). Returns the same form: a dict of each agent's action in the
        environment's own units and bounds (an int on discrete tasks), or an array
        (n, A) / (B, n, A) (continuous, padded) or (n,) / (B, n) (discrete).
        ``deterministic=False`` samples each discrete agent's action from its softmax;
        the continuous actors are deterministic, and get Gaussian noise of ``noise``
        times the half-range instead, clipped to the bounds."""
        as_dict = isinstance(observations, Mapping)
        obs = self._obs_array(observations) if as_dict else self._check_array(observations)
        single = obs.ndim == 2
        o = torch.as_tensor(obs[None] if single else obs, dtype=torch.float32)
        rng = rng if rng is not None else np.random.default_rng()
        with torch.no_grad():
            if self.discrete:
                lg = self._legal(legal, o.shape[0], as_dict, single)
                logits = self.actors(o, lg)
                if deterministic:
                    a = logits.argmax(-1).numpy()
                else:
                    p = torch.softmax(logits, -1).numpy().astype(np.float64)
                    c = np.cumsum(p / p.sum(-1, keepdims=True), -1)
                    u = rng.random((*p.shape[:-1], 1))
                    a = np.minimum((c < u).sum(-1), p.shape[-1] - 1)
                a = a.astype(np.int64)
            else:
                a = self.actors(o)[0].numpy()
                if not deterministic:
                    a = np.clip(
                        a + rng.normal(0, noise, a.shape) * (self.high - self.low) / 2,
                        self.low,
                        self.high,
                    ).astype(np.float32)
                    a = a * (self.high > self.low)
        a = a[0] if single else a
        if not as_dict:
            return a
        if self.discrete:
            return {ag: int(a[i]) for i, ag in enumerate(self.agent_ids)}
        return {ag: a[i, : self.action_sizes[i]].copy() for i, ag in enumerate(self.agent_ids)}

    def _obs_array(self, obs: Mapping[str, Any]) -> np.ndarray:
        # the environment's other agents (its frozen opponents) may be in the dict
        got, want = (
            set(obs) - set(self.record["agents"].get("fixed_ids") or ()),
            set(self.agent_ids),
        )
        if got != want:
            missing, unknown = sorted(want - got), sorted(got - want)
            raise PolicyInputError(
                "observations: agent ids "
                + "; ".join(
                    x
                    for x in (
                        f"missing {missing}" if missing else "",
                        f"unknown {unknown}" if unknown else "",
                    )
                    if x
                )
                + f" (the policy's agents: {list(self.agent_ids)})"
            )
        out = np.zeros((self.n_agents, self.spec.obs_dim), np.float32)
        for i, ag in enumerate(self.agent_ids):
            x = np.asarray(obs[ag], np.float32)
            if x.shape != (self.obs_sizes[i],):
                raise PolicyInputError(
                    f"observations[{ag!r}]: shape {x.shape}, expected ({self.obs_sizes[i]},)"
                )
            out[i, : self.obs_sizes[i]] = x
        return out

    def _check_array(self, obs) -> np.ndarray:
        x = np.asarray(obs, np.float32)
        want = (self.n_agents, self.spec.obs_dim)
        if x.ndim not in (2, 3) or x.shape[-2:] != want:
            raise PolicyInputError(
                f"observations: shape {x.shape}, expected {want} or "
                f"(batch, {want[0]}, {want[1]}) (agents {list(self.agent_ids)}"
                ", zero-padded to the widest observation), or a dict keyed "
                "by agent id"
            )
        return x

    def _legal(self, legal, B: int, as_dict: bool, single: bool) -> torch.Tensor | None:
        if legal is None:
            return None
        K = self.spec.n_actions_max
        if isinstance(legal, Mapping):
            if set(legal) != set(self.agent_ids):
                raise PolicyInputError(
                    f"legal: agent ids {sorted(legal)}, expected {list(self.agent_ids)}"
                )
            m = np.zeros((self.n_agents, K), bool)
            for i, ag in enumerate(self.agent_ids):
                x = np.asarray(legal[ag], bool)
                if x.shape != (self.spec.num_actions[i],):
                    raise PolicyInputError(
                        f"legal[{ag!r}]: shape {x.shape}, expected ({self.spec.num_actions[i]},)"
                    )
                m[i, : x.shape[0]] = x
            m = m[None]
        else:
            m = np.asarray(legal, bool)
            m = m[None] if m.ndim == 2 else m
            if m.shape[1:] != (self.n_agents, K) or m.shape[0] != B:
                raise PolicyInputError(
                    f"legal: shape {np.asarray(legal).shape}, expected "
                    f"({self.n_agents}, {K})" + ("" if single else f" with batch {B}")
                )
        return torch.as_tensor(m)


def checkpoint_of(path: Path) -> Path:
    """The checkpoint to load: ``path`` itself when it is one (intact), else the newest
    intact one of the run directory ``path``."""
    if not path.exists():
        raise CheckpointError(f"{path}: no such run or checkpoint directory")
    if (path / ".complete").exists() or (path / "rllib_checkpoint.json").exists():
        why = verify(path)
        if why is not None:
            raise CheckpointError(f"{path}: checkpoint not intact ({why})")
        return path
    found = latest_intact(path)
    if found is None:
        raise CheckpointError(
            f"{path}: no checkpoint (expected a run directory with "
            "checkpoints/update_N/, or one checkpoint directory)"
        )
    return found[0]


def _download(uri: str, into: Path) -> Path:
    """The checkpoint ``uri`` names (or the newest intact one of the run it names) as a
    local directory under ``into``."""
    import pyarrow.fs as pafs

    from plcql_ray.storage import resolve

    fs, root = resolve(uri)
    root = root.rstrip("/")

    def kind(p):
        return fs.get_file_info(p).type

    if kind(f"{root}/.complete") == pafs.FileType.File:
        ckpts = [root]
    else:
        sel = pafs.FileSelector(f"{root}/checkpoints", allow_not_found=True)
        ckpts = sorted(
            (
                i.path
                for i in fs.get_file_info(sel)
                if i.type == pafs.FileType.Directory and i.base_name.startswith("update_")
            ),
            reverse=True,
        )
        if not ckpts:
            raise CheckpointError(
                f"{uri}: no checkpoint (expected a run with "
                "checkpoints/update_N/, or one checkpoint)"
            )
    for ck in ckpts:
        local = into / ck.rstrip("/").rsplit("/", 1)[-1]
        pafs.copy_files(
            ck, str(local), source_filesystem=fs, destination_filesystem=pafs.LocalFileSystem()
        )
        if verify(local) is None:
            return local
    raise CheckpointError(f"{uri}: no intact checkpoint")


__all__ = ["Policy", "PolicyInputError"]
