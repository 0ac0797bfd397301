"""OG-MARL vaults (Flashbax's ``Vault`` format) in and out of this project's format.

A vault is ``<rel_dir>/<name>.vlt/<uid>/`` (OG-MARL's uids: ``Good``, ``Medium``, ``Poor``,
``Replay``): a ``metadata.json`` and one tensorstore array per field, each shaped
``(B, T, ...)``: B parallel streams, T steps along the time axis. OG-MARL's fields:

================================  ===============================================
vault field                       here
================================  ===============================================
``observations`` (B,T,N,O)        ``obs``; ``next_obs`` = the next step's
``actions`` (B,T,N) or (B,T,N,A)  ``actions`` (integers: discrete; floats:
                                  continuous); ``next_actions`` = the next step's
``rewards`` (B,T,N)               ``agent_rewards``; ``reward`` = the task's team
                                  reward of them (see below)
``terminals`` (B,T,N)             ``terminated`` where every agent's is set
``truncations`` (B,T,N)           ``truncated`` where any agent's is set
``infos.state`` (B,T,S)           ``state``; ``next_state`` = the next step's
                                  (absent: the agents' observations concatenated)
``infos.legals`` (B,T,N,K)        ``legal_actions``; ``next_legal_actions``
================================  ===============================================

A vault holds no observation after an episode's last step, so the last step of an
episode that ends by truncation (or where the vault ends) has no next state to
bootstrap from: it is dropped, and the step before it becomes the episode's truncated
end (the card counts the dropped steps). A terminal step needs none and is kept.

``export`` writes these fields and, under ``infos``, what the time axis cannot carry:
``plcql_next_observations``, ``plcql_next_state``, ``plcql_next_legals`` (discrete) and
``plcql_reward`` (the team reward), with this dataset's card in the vault's metadata, so
that converting an exported vault back gives the same rows and card. OG-MARL's loaders
read the fields they know and carry the others.

Flashbax (and the JAX CPU build it needs) is the optional extra ``[og-marl]``.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from plcql_ray.data.collect import empty_card
from plcql_ray.data.schema import DatasetCard, DatasetError
from plcql_ray.data.writer import DatasetWriter

INSTALL = "pip install -e '.[og-marl]'"
METADATA_FILE = "metadata.json"
REQUIRED = ("observations", "actions", "rewards", "terminals", "truncations")
EXTRA_PREFIX = "plcql_"
CARD_KEY = "plcql_ray_card"

# OG-MARL's published vaults (vault name without ``.vlt``) and the task here that plays
# the same scenario; a vault is linked to it only when its layout matches (sizes, action
# kind and count), else it trains without evaluation.
VAULT_TASKS = {
    "2halfcheetah": "mamujoco/halfcheetah-2x3",
    "6halfcheetah": "mamujoco/halfcheetah-6x1",
    "simple_spread": "mpe/spread-omar",
    "simple_tag": "mpe/tag-omar",
    "simple_world": "mpe/world-omar",
    "2s3z": "smax/2s3z",
    "3s_vs_5z": "smax/3s_vs_5z",
    "5m_vs_6m": "smax/5m_vs_6m",
    "6h_vs_8z": "smax/6h_vs_8z",
}


def _flashbax():
    try:
        from flashbax.vault import Vault
    except ImportError:
        raise DatasetError(f"OG-MARL vaults need flashbax: {INSTALL}") from None
    return Vault


@contextlib.contextmanager
def _quiet():
    """Flashbax prints a line for every vault it opens or creates."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


# ---- locating a vault ----------------------------------------------------------------


def vault_uids(vault_dir: str | Path) -> list[str]:
    """The uids (sub-directories with a ``metadata.json``) of ``<name>.vlt``."""
    d = Path(vault_dir)
    if not d.is_dir():
        raise DatasetError(
            f"{d}: no such directory (expected an OG-MARL vault, <name>.vlt/<uid>/metadata.json)"
        )
    return sorted(p.name for p in d.iterdir() if (p / METADATA_FILE).is_file())


def _locate(vault_dir: str | Path, uid: str | None) -> list[tuple[Path, str]]:
    """[(vault directory, uid)] for ``vault_dir`` (a ``.vlt`` directory or one uid's)."""
    d = Path(vault_dir)
    if (d / METADATA_FILE).is_file():  # the uid's own directory
        if uid not in (None, d.name, "all"):
            raise DatasetError(f"{d}: is the vault uid {d.name!r}, not {uid!r}")
        return [(d.parent, d.name)]
    uids = vault_uids(d)
    if not uids:
        raise DatasetError(
            f"{d}: not an OG-MARL vault (no <uid>/{METADATA_FILE} in it; a vault "
            "is <name>.vlt/<uid>/ as flashbax writes it)"
        )
    if uid == "all":
        return [(d, u) for u in uids]
    if uid is None:
        if len(uids) > 1:
            raise DatasetError(
                f"{d}: holds {len(uids)} datasets ({', '.join(uids)}): pass "
                "--uid NAME, or --uid all for each into OUT/<uid>"
            )
        return [(d, uids[0])]
    if uid not in uids:
        raise DatasetError(f"{d}: no uid {uid!r}; the vault has {', '.join(uids)}")
    return [(d, uid)]


def _metadata(vault_dir: Path, uid: str) -> dict[str, Any]:
    f = vault_dir / uid / METADATA_FILE
    try:
        meta = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{f}: not readable vault metadata ({e})") from None
    shape = meta.get("structure_shape")
    if not isinstance(shape, dict):
        raise DatasetError(f"{f}: no 'structure_shape' (not written by flashbax's Vault)")
    missing = [k for k in REQUIRED if k not in shape]
    if missing:
        raise DatasetError(
            f"{f}: no field(s) {missing}; OG-MARL's layout has "
            + ", ".join(REQUIRED)
            + " (and infos.state, infos.legals)"
        )
    return meta


def _vault_sha256(d: Path) -> str:
    """One digest of every file of a vault uid (paths and contents, in sorted order)."""
    h = hashlib.sha256()
    for p in sorted(x for x in d.rglob("*") if x.is_file()):
        h.update(str(p.relative_to(d)).encode() + b"\0")
        with open(p, "rb") as f:
            for chunk in iter(lambda f=f: f.read(1 << 22), b""):
                h.update(chunk)
    return h.hexdigest()


def read_vault(vault_dir: str | Path, uid: str) -> tuple[dict[str, np.ndarray], dict]:
    """A vault uid's fields as NumPy ``{name: (B, T, ...)}`` (``infos.x`` flattened to
    ``infos.x``) and its metadata."""
    vault_dir = Path(vault_dir)
    meta = _metadata(vault_dir, uid)
    Vault = _flashbax()
    try:
        with _quiet():
            v = Vault(
                vault_name=vault_dir.name, rel_dir=str(vault_dir.parent.resolve()), vault_uid=uid
            )
            exp = v.read().experience
    except Exception as e:  # noqa: BLE001 - tensorstore/zarr errors: one line naming the vault
        raise DatasetError(
            f"{vault_dir / uid}: flashbax cannot read the vault ({type(e).__name__}: {e})"
        ) from None
    out: dict[str, np.ndarray] = {}

    def walk(tree, prefix=""):
        for k, x in tree.items():
            if isinstance(x, dict):
                walk(x, f"{prefix}{k}.")
            else:
                out[prefix + k] = np.asarray(x)

    walk(exp)
    return out, meta


# ---- vault -> dataset ------------------------------------------------------------------


def _per_agent(a: np.ndarray, name: str, where: str, B: int, T: int, N: int) -> np.ndarray:
    if a.shape == (B, T):
        return np.repeat(a[..., None], N, axis=2)
    if a.shape == (B, T, N):
        return a
    if a.shape == (B, T, N, 1):
        return a[..., 0]
    raise DatasetError(
        f"{where}: field {name!r} has shape {list(a.shape)}, expected "
        f"[{B}, {T}, {N}] (one per agent) or [{B}, {T}]"
    )


def _link(
    task: str | None,
    name: str,
    n: int,
    obs_size: int,
    discrete: bool,
    act_size: int,
    num_actions: int | None,
    state_size: int | None,
    where: str,
):
    """(registered task or None, card task name, why it is not linked or None)."""
    from plcql_ray.data.convert import check_against, registered

    explicit = task is not None
    candidate = task or VAULT_TASKS.get(name)
    if candidate is None:
        return None, f"external/og-marl-{name}", f"no task here plays OG-MARL's {name!r}"
    reg = registered(candidate)
    if reg is None:
        why = (
            f"task {candidate!r} is not registered here"
            if explicit
            else f"{candidate} is not installed ({_install_hint(candidate)})"
        )
        return None, candidate if explicit else f"external/og-marl-{name}", why
    try:
        check_against(reg, where, n, [obs_size] * n, discrete, [act_size] * n)
        spec = reg.spec
        if discrete and num_actions is not None and list(spec.num_actions) != [num_actions] * n:
            raise DatasetError(
                f"{where}: does not match task {spec.task_id!r}: {num_actions} "
                f"actions per agent, task has {list(spec.num_actions)}"
            )
        if state_size is not None and state_size != spec.state_size:
            raise DatasetError(
                f"{where}: does not match task {spec.task_id!r}: state size "
                f"{state_size}, task has {spec.state_size}"
            )
        if state_size is None and "observations" not in spec.state:
            raise DatasetError(
                f"{where}: does not match task {spec.task_id!r}: the vault has "
                f"no infos.state and the task's state is {spec.state!r}"
            )
    except DatasetError as e:
        if explicit:
            raise
        return (
            None,
            f"external/og-marl-{name}",
            str(e).removeprefix(f"{where}: ").split(" (omit")[0],
        )
    return reg, spec.task_id, None


def _install_hint(task_id: str) -> str:
    from plcql_ray.envs.task import UNAVAILABLE

    for example, why in UNAVAILABLE.items():
        if example.split("/")[0] == task_id.split("/")[0]:
            return why() or "installed"
    return "not available"


def convert_og_marl(
    vault_dir: str | Path,
    out: str | Path,
    uid: str | None = None,
    task: str | None = None,
    overwrite: bool = False,
    shard_rows: int = 100_000,
) -> list[tuple[DatasetCard, str | None]]:
    """Convert one uid of a vault (or, with ``uid='all'``, each into ``out/<uid>``).

    Returns ``[(card, why it is not linked to an evaluable task, or None)]``.
    """
    targets = _locate(vault_dir, uid)
    for d, u in targets:  # every uid's metadata before anything is written
        _metadata(d, u)
    results = []
    for d, u in targets:
        dest = Path(out) / u if uid == "all" else Path(out)
        results.append(_convert_one(d, u, dest, task, overwrite, shard_rows))
    return results


class _Vault(NamedTuple):
    """A vault's fields, checked and reshaped (B episodes of T steps, N agents)."""

    obs: np.ndarray  # (B, T, N, O)
    acts: np.ndarray  # (B, T, N) discrete, (B, T, N, dim) continuous
    discrete: bool
    rewards: np.ndarray  # (B, T, N)
    term: np.ndarray  # (B, T, N) bool
    trunc: np.ndarray  # (B, T, N) bool
    state: np.ndarray | None  # (B, T, state) or None
    legals: np.ndarray | None  # (B, T, N, K) bool on discrete vaults
    K: int | None


def _read_fields(f: dict, where: str) -> _Vault:
    """The vault's fields with their shapes and values checked; errors name the field."""
    obs = f["observations"]
    if obs.ndim != 4:
        raise DatasetError(
            f"{where}: field 'observations' has shape {list(obs.shape)}, "
            "expected [B, T, agents, obs]"
        )
    B, T, N, _ = obs.shape
    if B * T == 0:
        raise DatasetError(f"{where}: the vault is empty")
    acts = f["actions"]
    discrete = np.issubdtype(acts.dtype, np.integer)
    if discrete:
        acts = _per_agent(acts, "actions", where, B, T, N).astype(np.int64)
    elif acts.shape[:3] != (B, T, N) or acts.ndim != 4:
        raise DatasetError(
            f"{where}: field 'actions' has shape {list(acts.shape)}, expected "
            f"[{B}, {T}, {N}] (discrete) or [{B}, {T}, {N}, dim] (continuous)"
        )
    rewards = _per_agent(f["rewards"], "rewards", where, B, T, N).astype(np.float32)
    term = _per_agent(f["terminals"], "terminals", where, B, T, N) > 0.5
    trunc = _per_agent(f["truncations"], "truncations", where, B, T, N) > 0.5
    state = f.get("infos.state")
    if state is not None and (state.ndim != 3 or state.shape[:2] != (B, T)):
        raise DatasetError(
            f"{where}: field 'infos.state' has shape {list(state.shape)}, "
            f"expected [{B}, {T}, state]"
        )
    legals = f.get("infos.legals")
    K = None
    if discrete:
        if legals is None:
            K = int(acts.max()) + 1
            legals = np.ones((B, T, N, K), bool)
        elif legals.shape[:3] != (B, T, N) or legals.ndim != 4:
            raise DatasetError(
                f"{where}: field 'infos.legals' has shape {list(legals.shape)}, "
                f"expected [{B}, {T}, {N}, actions]"
            )
        legals = legals > 0.5
        K = legals.shape[3]
        if acts.min() < 0 or acts.max() >= K:
            raise DatasetError(
                f"{where}: field 'actions' holds {int(acts.min())}..."
                f"{int(acts.max())}, outside the {K} legal-action slots"
            )
    return _Vault(obs, acts, discrete, rewards, term, trunc, state, legals, K)


def _team_reward(f: dict, v: _Vault, card: DatasetCard, reg, extras: bool) -> np.ndarray:
    """(B, T) team reward: the exported one, the linked task's, the agents' shared one, or
    their sum (the card says which)."""
    B, T = v.obs.shape[:2]
    if extras:
        return f[f"infos.{EXTRA_PREFIX}reward"].astype(np.float32).reshape(B, T)
    if reg is not None:
        return np.array([[reg.team_reward(r) for r in rb] for rb in v.rewards], np.float32)
    if np.all(v.rewards == v.rewards[..., :1]):
        card.reward = "the agents' shared reward (every agent's is equal in the vault)"
        return v.rewards[..., 0].copy()
    card.reward = "sum of the agents' rewards"
    return v.rewards.sum(axis=2)


def _convert_one(
    vault_dir: Path, uid: str, out: Path, task: str | None, overwrite: bool, shard_rows: int
) -> tuple[DatasetCard, str | None]:
    where = str(vault_dir / uid)
    f, meta = read_vault(vault_dir, uid)
    v = _read_fields(f, where)
    B, T, N, O = v.obs.shape
    discrete, acts, state = v.discrete, v.acts, v.state
    ours = meta.get(CARD_KEY)
    extras = ours is not None and f"infos.{EXTRA_PREFIX}next_observations" in f

    # the card: ours (a vault exported here), else the linked task's, else the data's own
    vault_name = vault_dir.name.removesuffix(".vlt")
    why = None
    if extras:
        card = DatasetCard.from_dict(
            {k: x for k, x in ours.items() if k != "shards"},
            where=f"{where}/{METADATA_FILE}: {CARD_KEY}",
        )
        reg = None
    else:
        reg, name, why = _link(
            task,
            vault_name,
            N,
            O,
            discrete,
            1 if discrete else acts.shape[3],
            v.K,
            None if state is None else state.shape[2],
            where,
        )
        card = _card(
            reg,
            name,
            N,
            O,
            state,
            discrete,
            acts,
            v.K,
            uid,
            vault_name,
            _longest_episode(v.term.all(axis=2), v.trunc.any(axis=2)),
        )
    team = _team_reward(f, v, card, reg, extras)
    if not extras and not discrete and reg is not None:
        lo, hi = reg.spec.padded_bounds()
        if (acts < lo - 1e-5).any() or (acts > hi + 1e-5).any():
            raise DatasetError(
                f"{where}: field 'actions' in [{acts.min():.3g}, "
                f"{acts.max():.3g}], outside task {reg.spec.task_id!r}'s bounds"
            )
    for k in ("observations", "rewards") + (() if discrete else ("actions",)):
        if not np.all(np.isfinite(f[k])):
            raise DatasetError(f"{where}: field {k!r} contains NaN or inf")

    state = (v.obs.reshape(B, T, N * O) if state is None else state).astype(np.float32)
    terminated = v.term.all(axis=2)
    truncated = v.trunc.any(axis=2) & ~terminated
    if not discrete and acts.shape[3] > card.act_max:  # padded past every agent's size
        acts = acts[..., : card.act_max]
    steps = v._replace(acts=acts, state=state)
    dropped = 0
    with DatasetWriter(out, card, shard_rows=shard_rows, overwrite=overwrite) as w:
        for b in range(B):
            if extras:
                _write_exported(w, f, steps, b, team, terminated, truncated, card)
            else:
                dropped += _write_vault_episodes(w, steps, b, team, terminated, truncated)
        og = {
            "vault": vault_name,
            "uid": uid,
            "sha256": _vault_sha256(vault_dir / uid),
            "metadata": {k: x for k, x in meta.items() if k != CARD_KEY},
            "fields": {k: list(x.shape) for k, x in f.items()},
            "field_mapping": _mapping(f, extras),
            "dropped_steps": dropped,
            "linked_task": None if extras else (None if reg is None else reg.spec.task_id),
            "not_linked_because": why,
        }
        if not extras:
            w.card.generator.update({"converted_from": "og-marl", "source": vault_name})
        w.card.generator["og_marl"] = og
    return w.card, why


def _write_exported(
    w: DatasetWriter,
    f: dict,
    v: _Vault,
    b: int,
    team: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    card: DatasetCard,
) -> None:
    """Vault episode row ``b`` of a vault exported here: its next observations, states and
    legal actions are stored, so every step is kept."""
    T, width = v.obs.shape[1], card.obs_max
    ends = terminated[b] | truncated[b]
    ends[-1] = True
    nxt = {k: f[f"infos.{EXTRA_PREFIX}{k}"][b] for k in ("next_observations", "next_state")}
    starts = np.r_[0, np.flatnonzero(ends[:-1]) + 1]
    stops = np.r_[starts[1:], T]
    for s, e in zip(starts, stops):
        ep = dict(
            state=v.state[b, s:e],
            obs=v.obs[b, s:e, :, :width],
            actions=v.acts[b, s:e],
            reward=team[b, s:e],
            next_state=nxt["next_state"][s:e].astype(np.float32),
            next_obs=nxt["next_observations"][s:e, :, :width],
            terminated=terminated[b, s:e],
            truncated=truncated[b, s:e],
        )
        if card.has_agent_rewards:
            ep["agent_rewards"] = v.rewards[b, s:e]
        if v.discrete:
            ep["legal_actions"] = v.legals[b, s:e].astype(np.uint8)
            ep["next_legal_actions"] = (f[f"infos.{EXTRA_PREFIX}next_legals"][b, s:e] > 0.5).astype(
                np.uint8
            )
        w.add_episode(**ep)


def _write_vault_episodes(
    w: DatasetWriter,
    v: _Vault,
    b: int,
    team: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
) -> int:
    """Vault episode row ``b`` of an OG-MARL vault: the next observation is the next
    step's, so an episode that does not terminate loses its last step (no next state).
    Returns the steps dropped."""
    T = v.obs.shape[1]
    ends = terminated[b] | truncated[b]
    ends[-1] = True
    starts = np.r_[0, np.flatnonzero(ends[:-1]) + 1]
    stops = np.r_[starts[1:], T]
    dropped = 0
    for s, e in zip(starts, stops):
        last = e - 1
        if not terminated[b, last]:  # truncated or cut by the vault's end
            dropped += 1
            e, last = e - 1, e - 2  # no next state for the old last step
            if e <= s:
                continue
        idx = np.arange(s, e)
        nx = np.minimum(idx + 1, T - 1)
        if terminated[b, last]:
            nx[-1] = last  # no bootstrap from a terminal: any in-range row
        ep = dict(
            state=v.state[b, s:e],
            obs=v.obs[b, s:e].astype(np.float32),
            actions=v.acts[b, s:e].astype(np.int64 if v.discrete else np.float32),
            reward=team[b, s:e],
            next_state=v.state[b, nx],
            next_obs=v.obs[b, nx].astype(np.float32),
            terminated=terminated[b, s:e],
            truncated=np.r_[np.zeros(e - s - 1, bool), not terminated[b, last]],
            agent_rewards=v.rewards[b, s:e],
        )
        if v.discrete:
            ep["legal_actions"] = v.legals[b, s:e].astype(np.uint8)
            ep["next_legal_actions"] = v.legals[b, nx].astype(np.uint8)
        w.add_episode(**ep)
    return dropped


def _mapping(f: dict, extras: bool) -> dict[str, str]:
    m = {
        "observations": "obs, next_obs (the next step's)",
        "actions": "actions, next_actions (the next step's)",
        "rewards": "agent_rewards (reward: the team reward of them)",
        "terminals": "terminated (every agent's set)",
        "truncations": "truncated (any agent's set)",
    }
    m["infos.state"] = (
        "state, next_state"
        if "infos.state" in f
        else "absent: state = the agents' observations concatenated"
    )
    if "infos.legals" in f:
        m["infos.legals"] = "legal_actions, next_legal_actions"
    if extras:
        m.update(
            {
                f"infos.{EXTRA_PREFIX}{k}": v
                for k, v in (
                    ("next_observations", "next_obs"),
                    ("next_state", "next_state"),
                    ("next_legals", "next_legal_actions"),
                    ("reward", "reward"),
                )
                if f"infos.{EXTRA_PREFIX}{k}" in f
            }
        )
    return m


def _longest_episode(terminated: np.ndarray, truncated: np.ndarray) -> int:
    longest = 1
    for b in range(terminated.shape[0]):
        ends = terminated[b] | truncated[b]
        ends[-1] = True
        starts = np.r_[0, np.flatnonzero(ends[:-1]) + 1]
        longest = max(longest, int(np.diff(np.r_[starts, len(ends)]).max()))
    return longest


def _card(
    reg, name, N, O, state, discrete, acts, K, uid, vault_name, episode_length
) -> DatasetCard:
    desc = f"OG-MARL vault {vault_name} ({uid})"
    if reg is not None:
        card = empty_card(reg, uid, desc, None)
        card.has_agent_rewards = True
        if "observations" in reg.spec.state and state is not None:
            card.state = "infos.state of the vault"
        return card
    if discrete:
        bounds = dict(action_sizes=[1] * N, num_actions=[K] * N)
    else:
        A = acts.shape[3]
        lo, hi = float(acts.min()), float(acts.max())
        lo, hi = (-1.0, 1.0) if lo >= -1.0 - 1e-6 and hi <= 1.0 + 1e-6 else (lo, hi)
        bounds = dict(action_sizes=[A] * N, action_low=[[lo] * A] * N, action_high=[[hi] * A] * N)
    return DatasetCard(
        task=name,
        agent_ids=[f"agent_{i}" for i in range(N)],
        obs_sizes=[O] * N,
        action_kind="discrete" if discrete else "continuous",
        **bounds,
        state_size=int(state.shape[2]) if state is not None else N * O,
        episode_length=int(episode_length),
        quality=uid,
        behaviour_policy=desc,
        seed=None,
        reference_returns={"random": None, "expert": None},
        state="infos.state of the vault"
        if state is not None
        else "concatenation of the agents' observations",
        has_agent_rewards=True,
        env_settings={},
        generator={},
    )


# ---- dataset -> vault ------------------------------------------------------------------


def export_og_marl(
    dataset: str | Path,
    vault_dir: str | Path,
    uid: str | None = None,
    overwrite: bool = False,
    chunk: int = 100_000,
) -> Path:
    """Write ``dataset`` as ``vault_dir/<uid>`` (default uid: the dataset's quality) in
    OG-MARL's layout; atomic: built beside it and moved into place when complete."""
    from plcql_ray.data.reader import load_arrays, load_card

    Vault = _flashbax()
    from flashbax.buffers.trajectory_buffer import TrajectoryBufferState

    card = load_card(dataset)
    a = load_arrays(dataset)
    uid = uid or card.quality
    vault_dir = Path(vault_dir)
    dest = vault_dir / uid
    if dest.exists() and not overwrite:
        raise DatasetError(f"{dest}: exists (pass --overwrite to replace it)")
    T, n = len(a["reward"]), card.n_agents

    def per_agent(x):
        return np.repeat(np.asarray(x)[:, None], n, axis=1)

    exp: dict[str, Any] = {
        "observations": a["obs"].astype(np.float32),
        "actions": a["actions"].astype(np.int32 if card.discrete else np.float32),
        "rewards": (
            a["agent_rewards"] if card.has_agent_rewards else per_agent(a["reward"])
        ).astype(np.float32),
        "terminals": per_agent(a["terminated"]).astype(bool),
        "truncations": per_agent(a["truncated"]).astype(bool),
        "infos": {
            "state": a["state"].astype(np.float32),
            f"{EXTRA_PREFIX}next_observations": a["next_obs"].astype(np.float32),
            f"{EXTRA_PREFIX}next_state": a["next_state"].astype(np.float32),
            f"{EXTRA_PREFIX}reward": a["reward"].astype(np.float32),
        },
    }
    if card.discrete:
        exp["infos"]["legals"] = a["legal_actions"].astype(bool)
        exp["infos"][f"{EXTRA_PREFIX}next_legals"] = a["next_legal_actions"].astype(bool)

    def tree(fn):
        return {
            k: ({kk: fn(vv) for kk, vv in v.items()} if isinstance(v, dict) else fn(v))
            for k, v in exp.items()
        }

    vault_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{uid}.tmp-", dir=vault_dir))
    try:
        meta = {
            CARD_KEY: card.to_dict(with_shards=False),
            "source": "plcql_ray",
            "task": card.task,
            "n_agents": n,
            "transitions": T,
        }
        with _quiet():
            v = Vault(
                vault_name="v",
                experience_structure=tree(lambda x: x[None, :1]),
                rel_dir=str(tmp.resolve()),
                vault_uid=uid,
                metadata=meta,
            )
            for s in range(0, T, chunk):
                part = tree(lambda x, s=s: x[None, s : s + chunk])
                state = TrajectoryBufferState(
                    experience=part, current_index=min(chunk, T - s), is_full=False
                )
                v.write(state, source_interval=(0, min(chunk, T - s)))
        if dest.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{uid}.old-", dir=vault_dir))
            os.replace(dest, trash / "old")
            os.replace(tmp / "v" / uid, dest)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp / "v" / uid, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dest
