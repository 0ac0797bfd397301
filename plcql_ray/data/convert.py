"""Converters from the papers' dataset files into this project's format (with a full card).

- ``omar``: a directory with, per agent i, ``obs_i.npy``, ``acs_i.npy``, ``rews_i.npy``,
  ``next_obs_i.npy``, ``dones_i.npy`` (shape [N, dim] or [N]); MaMuJoCo directories also
  have ``states_i.npy`` and ``next_states_i.npy``. Rows are consecutive env steps; an
  episode ends where ``dones`` is set, where the next row does not continue it
  (``next_obs[t] != obs[t+1]``) or after ``episode_length`` steps (25 for MPE). a' is the
  next row's actions within an episode.
- ``cfcql-smac``: CFCQL's (pymarl) HDF5 episode batches with keys ``state``, ``obs``,
  ``actions`` (integer, [..., 1]), ``avail_actions``, ``reward``, ``terminated``,
  ``filled``, shaped [episodes, T+1, (agents,) dim]; step t of an episode is a transition
  when ``filled`` is 1, and its next state/obs/legal actions are at t+1.

With ``--task`` naming a registered task, the card takes the task's spec (bounds,
references, env settings) after the shapes are checked against it; otherwise the card
describes the data alone and names the task ``--task`` (or ``external/<source name>``);
such datasets train but cannot be evaluated in an environment.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from plcql_ray.data.collect import empty_card
from plcql_ray.data.schema import DatasetCard, DatasetError
from plcql_ray.data.writer import DatasetWriter
from plcql_ray.envs import UnknownTaskError, get_task


def registered(task: str | None):
    if task is None:
        return None
    try:
        return get_task(task)
    except UnknownTaskError:  # e.g. smac/3m: converted without an environment
        return None


def check_against(task, where: str, n: int, obs_sizes, discrete: bool, act_sizes) -> None:
    spec = task.spec
    problems = []
    if n != spec.n_agents:
        problems.append(f"{n} agents, task has {spec.n_agents}")
    elif list(obs_sizes) != list(spec.obs_sizes):
        problems.append(f"obs sizes {list(obs_sizes)}, task has {list(spec.obs_sizes)}")
    if discrete != (spec.action_kind == "discrete"):
        problems.append(
            f"{'discrete' if discrete else 'continuous'} actions, task has {spec.action_kind}"
        )
    elif not discrete and list(act_sizes) != list(spec.action_sizes):
        problems.append(f"action sizes {list(act_sizes)}, task has {list(spec.action_sizes)}")
    if problems:
        raise DatasetError(
            f"{where}: does not match task {spec.task_id!r}: "
            + "; ".join(problems)
            + " (omit --task to convert it as external data)"
        )


def _load(path: Path, name: str) -> np.ndarray:
    f = path / name
    if not f.exists():
        raise DatasetError(
            f"{f}: missing (an OMAR directory has obs_i, acs_i, rews_i, "
            "next_obs_i and dones_i .npy files per agent i)"
        )
    try:
        return np.load(f, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file gets the same message
        raise DatasetError(f"{f}: not a readable .npy array ({e})") from None


def _as2d(a: np.ndarray, f: str) -> np.ndarray:
    if a.ndim == 1:
        return a[:, None]
    if a.ndim == 2:
        return a
    if a.ndim == 3 and a.shape[1] == 1:
        return a[:, 0]
    raise DatasetError(f"{f}: expected shape [N, dim] or [N], got {list(a.shape)}")


def convert_omar(
    src: str | Path,
    out: str | Path,
    task: str | None = None,
    episode_length: int | None = None,
    overwrite: bool = False,
    shard_rows: int = 100_000,
) -> DatasetCard:
    src = Path(src)
    if not src.is_dir():
        raise DatasetError(f"{src}: not a directory (OMAR data is a directory of .npy files)")
    n = 0
    while (src / f"obs_{n}.npy").exists():
        n += 1
    if n == 0:
        raise DatasetError(
            f"{src}: no obs_0.npy (expected obs_i.npy, acs_i.npy, rews_i.npy, "
            "next_obs_i.npy, dones_i.npy per agent i)"
        )
    has_states = (src / "states_0.npy").exists()
    d = _read_omar_arrays(src, n, has_states)
    N = len(d["obs"][0])
    for i in range(n):
        if d["next_obs"][i].shape[1] != d["obs"][i].shape[1]:
            raise DatasetError(
                f"{src / f'next_obs_{i}.npy'}: width {d['next_obs'][i].shape[1]}"
                f", obs_{i}.npy has {d['obs'][i].shape[1]}"
            )
    obs_sizes = [d["obs"][i].shape[1] for i in range(n)]
    act_sizes = [d["acs"][i].shape[1] for i in range(n)]
    reg = registered(task)
    if reg is not None:
        _check_omar_task(reg, src, d, obs_sizes, act_sizes)
    # time limit: the task's; OMAR's MPE episodes are 25 steps, its MaMuJoCo ones 1000
    L = episode_length or (reg.spec.episode_length if reg else (1000 if has_states else 25))
    O, A = max(obs_sizes), max(act_sizes)

    def pad(parts, width):
        out = np.zeros((N, n, width), np.float32)
        for i, p in enumerate(parts):
            out[:, i, : p.shape[1]] = p
        return out

    obs, nobs = pad(d["obs"], O), pad(d["next_obs"], O)
    acts = pad(d["acs"], A)
    rews = np.stack(d["rews"], axis=1).astype(np.float32)  # (N, n)
    dones = np.stack(d["dones"], axis=1).astype(bool).all(axis=1)
    if has_states:
        state = d["states"][0].astype(np.float32)
        nstate = d["next_states"][0].astype(np.float32)
        team = rews[:, 0]  # MaMuJoCo: every agent gets the shared reward
    else:
        state = np.concatenate(d["obs"], axis=1).astype(np.float32)
        nstate = np.concatenate(d["next_obs"], axis=1).astype(np.float32)
        team = rews.sum(axis=1)
    if reg is not None:
        team = np.array([reg.team_reward(r) for r in rews], np.float32)
    starts, dones = _omar_episodes(obs, nobs, dones, L)
    flat = [np.asarray(x, np.float32) for x in d["acs"]]
    lo = min(float(x.min()) for x in flat)
    hi = max(float(x.max()) for x in flat)
    low, high = (-1.0, 1.0) if lo >= -1.0 - 1e-6 and hi <= 1.0 + 1e-6 else (lo, hi)
    name = task or f"external/omar-{src.name}"
    card = _card(
        reg,
        name,
        n,
        obs_sizes,
        state.shape[1],
        False,
        act_sizes=act_sizes,
        low=low,
        high=high,
        episode_length=L or int(np.diff([*starts, N]).max()),
        has_agent_rewards=True,
        source=("omar", src),
        state_desc="states_0.npy" if has_states else "concatenation of the agents' observations",
        reward_desc="shared reward (rews_0)" if has_states else "sum of the agents' rewards",
    )
    with DatasetWriter(out, card, shard_rows=shard_rows, overwrite=overwrite) as w:
        for s, e in zip(starts, [*starts[1:], N]):
            T = e - s
            w.add_episode(
                state=state[s:e],
                obs=obs[s:e],
                actions=acts[s:e],
                reward=team[s:e],
                agent_rewards=rews[s:e],
                next_state=nstate[s:e],
                next_obs=nobs[s:e],
                terminated=dones[s:e],
                truncated=np.r_[np.zeros(T - 1, bool), ~dones[e - 1]],
            )
    return w.card


def _check_omar_task(reg, src: Path, d: dict[str, list[np.ndarray]], obs_sizes, act_sizes) -> None:
    """The data fits the task it is linked to: agents, sizes and the action bounds."""
    check_against(reg, str(src), len(obs_sizes), obs_sizes, False, act_sizes)
    for i, (lo_i, hi_i) in enumerate(zip(reg.spec.action_low, reg.spec.action_high)):
        a_i = d["acs"][i]
        if (a_i < np.asarray(lo_i) - 1e-5).any() or (a_i > np.asarray(hi_i) + 1e-5).any():
            raise DatasetError(
                f"{src / f'acs_{i}.npy'}: actions in [{a_i.min():.3g}, {a_i.max():.3g}], "
                f"outside task {reg.spec.task_id!r}'s bounds [{min(lo_i)}, {max(hi_i)}]"
            )


def _read_omar_arrays(src: Path, n: int, has_states: bool) -> dict[str, list[np.ndarray]]:
    """Every agent's arrays (obs, acs, rews, next_obs, dones, and the states where the
    data has them), each checked: 2-D (rews and dones flattened), finite, one row count."""
    keys = ["obs", "acs", "rews", "next_obs", "dones"] + (
        ["states", "next_states"] if has_states else []
    )
    d: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    N = None
    for i in range(n):
        for k in keys:
            a = _load(src, f"{k}_{i}.npy")
            if k in ("rews", "dones"):
                a = a.reshape(len(a), -1)
                if a.shape[1] != 1:
                    raise DatasetError(
                        f"{src / f'{k}_{i}.npy'}: expected shape [N] or [N, 1], got {list(a.shape)}"
                    )
                a = a[:, 0]
            else:
                a = _as2d(a, str(src / f"{k}_{i}.npy"))
            if N is None:
                N = len(a)
            if len(a) != N:
                raise DatasetError(f"{src / f'{k}_{i}.npy'}: {len(a)} rows, obs_0.npy has {N}")
            if not np.all(np.isfinite(a)):
                raise DatasetError(f"{src / f'{k}_{i}.npy'}: contains NaN or inf")
            d[k].append(a)
    return d


def _omar_episodes(
    obs: np.ndarray, nobs: np.ndarray, dones: np.ndarray, L: int | None
) -> tuple[list[int], np.ndarray]:
    """(episode start rows, terminations): an episode ends at a done, a break in
    continuity (next_obs differs from the next row's obs) or its L-th step; a done at the
    time limit is a truncation (OMAR's and CFCQL's ``dones`` is also set there, and these
    tasks have no terminal states), so only a done before the limit terminates."""
    N = len(obs)
    cont = np.zeros(N, bool)
    cont[:-1] = np.all(np.isclose(nobs[:-1], obs[1:], atol=1e-5), axis=(1, 2))
    ends = dones | ~cont
    starts, t_in = [], 0
    at_limit = np.zeros(N, bool)  # the row is an episode's L-th step
    for r in range(N):
        if t_in == 0:
            starts.append(r)
        t_in += 1
        at_limit[r] = L is not None and t_in >= L
        if ends[r] or at_limit[r]:
            ends[r], t_in = True, 0
    return starts, dones & ~at_limit


def convert_cfcql_smac(
    src: str | Path,
    out: str | Path,
    task: str | None = None,
    overwrite: bool = False,
    shard_rows: int = 100_000,
) -> DatasetCard:
    src = Path(src)
    a = _read_cfcql_h5(src)
    E, T1, n, O = a["obs"].shape
    K = a["avail_actions"].shape[3]
    reg = registered(task)
    if reg is not None:
        check_against(reg, str(src), n, [O] * n, True, [1] * n)
    filled = a["filled"][..., 0].astype(bool)
    lengths = filled.sum(axis=1)
    name = task or f"external/cfcql-smac-{src.stem}"
    card = _card(
        reg,
        name,
        n,
        [O] * n,
        a["state"].shape[2],
        True,
        num_actions=[K] * n,
        episode_length=int(max(1, T1 - 1)),
        has_agent_rewards=False,
        source=("cfcql-smac", src),
    )
    acts = a["actions"][..., 0].astype(np.int64)
    with DatasetWriter(out, card, shard_rows=shard_rows, overwrite=overwrite) as w:
        for e in range(E):
            if lengths[e]:
                _write_cfcql_episode(w, a, acts, filled, int(lengths[e]), e, src)
    return w.card


def _read_cfcql_h5(src: Path) -> dict[str, np.ndarray]:
    """A CFCQL (pymarl) SMAC episode batch's arrays, shapes and dtypes checked."""
    import h5py

    if not src.is_file():
        raise DatasetError(f"{src}: no such file (expected CFCQL's SMAC .h5 episode batch)")
    need = ("state", "obs", "actions", "avail_actions", "reward", "terminated", "filled")
    try:
        f = h5py.File(src, "r")
    except OSError as e:
        raise DatasetError(f"{src}: not an HDF5 file ({e})") from None
    with f:
        missing = [k for k in need if k not in f]
        if missing:
            raise DatasetError(
                f"{src}: missing key(s) {missing}; a CFCQL SMAC file has " + ", ".join(need)
            )
        a = {k: np.asarray(f[k]) for k in need}
    E, T1 = a["state"].shape[:2]
    shapes = {
        "state": 3,
        "obs": 4,
        "actions": 4,
        "avail_actions": 4,
        "reward": 3,
        "terminated": 3,
        "filled": 3,
    }
    for k, nd in shapes.items():
        if a[k].ndim == nd - 1 and k in ("reward", "terminated", "filled"):
            a[k] = a[k][..., None]
        if a[k].ndim != nd or a[k].shape[:2] != (E, T1):
            raise DatasetError(
                f"{src}: {k!r} has shape {list(a[k].shape)}, expected "
                f"[{E}, {T1}, ...] with {nd} dimensions"
            )
    n = a["obs"].shape[2]
    if a["actions"].shape[2:] != (n, 1):
        raise DatasetError(
            f"{src}: 'actions' has shape {list(a['actions'].shape)}, expected [{E}, {T1}, {n}, 1]"
        )
    if not np.issubdtype(a["actions"].dtype, np.integer):
        raise DatasetError(f"{src}: 'actions' has dtype {a['actions'].dtype}, expected integers")
    if a["avail_actions"].shape[2] != n:
        raise DatasetError(
            f"{src}: 'avail_actions' has {a['avail_actions'].shape[2]} agents, 'obs' has {n}"
        )
    return a


def _write_cfcql_episode(
    w: DatasetWriter,
    a: dict[str, np.ndarray],
    acts: np.ndarray,
    filled: np.ndarray,
    T: int,
    e: int,
    src: Path,
) -> None:
    """Episode ``e`` (T filled steps and the final state after them), its actions checked
    against the legal ones."""
    n = acts.shape[2]
    T1 = filled.shape[1]
    if not filled[e, :T].all():
        raise DatasetError(f"{src}: episode {e}: 'filled' is not a prefix of ones")
    if T >= T1:
        raise DatasetError(
            f"{src}: episode {e}: all {T1} steps filled, no slot for the "
            "final state (pymarl stores T+1 steps)"
        )
    term = a["terminated"][e, :T, 0].astype(bool)
    if term[:-1].any():
        raise DatasetError(f"{src}: episode {e}: terminated before its last filled step")
    legal = a["avail_actions"][e, : T + 1].astype(np.uint8)
    bad = ~legal[np.arange(T)[:, None], np.arange(n)[None], acts[e, :T]].astype(bool)
    if bad.any():
        t, i = map(int, np.argwhere(bad)[0])
        raise DatasetError(
            f"{src}: episode {e} step {t} agent {i}: action {acts[e, t, i]} is not in avail_actions"
        )
    w.add_episode(
        state=a["state"][e, :T].astype(np.float32),
        obs=a["obs"][e, :T].astype(np.float32),
        actions=acts[e, :T],
        reward=a["reward"][e, :T, 0].astype(np.float32),
        next_state=a["state"][e, 1 : T + 1].astype(np.float32),
        next_obs=a["obs"][e, 1 : T + 1].astype(np.float32),
        terminated=term,
        truncated=np.r_[np.zeros(T - 1, bool), ~term[-1]],
        legal_actions=legal[:T],
        next_legal_actions=legal[1:],
    )


def _card(
    reg,
    name,
    n,
    obs_sizes,
    state_size,
    discrete,
    act_sizes=None,
    low=None,
    high=None,
    num_actions=None,
    episode_length=25,
    has_agent_rewards=False,
    source=("", ""),
    state_desc="as stored in the source",
    reward_desc="team reward as stored in the source",
):

    kind, path = source
    generator = {"converted_from": kind, "source": Path(path).name}
    if reg is not None:
        card = empty_card(reg, "converted", f"{kind} dataset ({Path(path).name})", None)
        card.generator.update(generator)
        card.has_agent_rewards = has_agent_rewards
        return card
    return DatasetCard(
        task=name,
        agent_ids=[f"agent_{i}" for i in range(n)],
        obs_sizes=list(obs_sizes),
        action_kind="discrete" if discrete else "continuous",
        action_sizes=[1] * n if discrete else list(act_sizes),
        action_low=None if discrete else [[low] * s for s in act_sizes],
        action_high=None if discrete else [[high] * s for s in act_sizes],
        num_actions=list(num_actions) if discrete else None,
        state_size=int(state_size),
        episode_length=int(episode_length),
        quality="converted",
        behaviour_policy=f"{kind} dataset ({Path(path).name})",
        seed=None,
        reference_returns={"random": None, "expert": None},
        reward=reward_desc,
        state=state_desc,
        has_agent_rewards=has_agent_rewards,
        env_settings={},
        generator=generator,
    )
