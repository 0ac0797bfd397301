"""Files in other projects' dataset layouts, written for the converter tests."""

from __future__ import annotations

import h5py
import numpy as np


def smac_file(path, lengths=(5, 3, 4), T1=6, n=2, O=5, S=7, K=4, terminated=(1, 0, 1), seed=0):
    rng = np.random.default_rng(seed)
    E = len(lengths)
    avail = (rng.random((E, T1, n, K)) < 0.7).astype(np.int64)
    avail[..., 0] = 1  # no-op always available
    acts = np.zeros((E, T1, n, 1), np.int64)
    filled = np.zeros((E, T1, 1), np.int64)
    term = np.zeros((E, T1, 1), np.int64)
    for e, L in enumerate(lengths):
        filled[e, :L] = 1
        term[e, L - 1] = terminated[e]
        for t in range(L):
            for i in range(n):
                acts[e, t, i, 0] = rng.choice(np.flatnonzero(avail[e, t, i]))
    data = dict(
        state=rng.normal(size=(E, T1, S)).astype(np.float32),
        obs=rng.normal(size=(E, T1, n, O)).astype(np.float32),
        actions=acts,
        avail_actions=avail,
        reward=rng.normal(size=(E, T1, 1)).astype(np.float32),
        terminated=term,
        filled=filled,
    )
    with h5py.File(path, "w") as f:
        for k, v in data.items():
            f.create_dataset(k, data=v)
    return data


def og_marl_vault(
    root, name, uid, ends, n=2, O=3, A=2, S=5, K=None, state=True, seed=0, agent_terminal=None
):
    """An OG-MARL vault written by flashbax's own ``Vault``: one stream (B = 1) whose time
    axis holds episodes ending at ``ends`` = [(step, "terminal" | "truncation")]; steps
    after the last end are an episode the vault cuts off. ``K``: discrete with K actions
    (``infos.legals`` set), else continuous with A dims in [-1, 1]. ``agent_terminal``:
    (step, agent) whose own terminal is set mid-episode (an agent that dies, as in SMAC).
    Values encode their position: obs[t, i, j] = t + i / 10 + j / 100."""
    from flashbax.buffers.trajectory_buffer import TrajectoryBufferState
    from flashbax.vault import Vault

    rng = np.random.default_rng(seed)
    T = max(s for s, _ in ends) + 4
    t = np.arange(T, dtype=np.float32)
    obs = (
        t[:, None, None] + np.arange(n)[None, :, None] / 10 + np.arange(O)[None, None, :] / 100
    ).astype(np.float32)
    terminals = np.zeros((T, n), bool)
    truncations = np.zeros((T, n), bool)
    for s, kind in ends:
        (terminals if kind == "terminal" else truncations)[s] = True
    if agent_terminal is not None:
        terminals[agent_terminal] = True
    exp = {
        "observations": obs,
        "rewards": rng.normal(size=(T, n)).astype(np.float32),
        "terminals": terminals,
        "truncations": truncations,
        "infos": {},
    }
    if K is None:
        exp["actions"] = rng.uniform(-1, 1, size=(T, n, A)).astype(np.float32)
    else:
        legals = rng.random((T, n, K)) < 0.6
        legals[..., 0] = True
        exp["actions"] = np.array(
            [[rng.choice(np.flatnonzero(legals[s, i])) for i in range(n)] for s in range(T)],
            np.int32,
        )
        exp["infos"]["legals"] = legals
    if state:
        exp["infos"]["state"] = (t[:, None] + np.arange(S)[None] / 100).astype(np.float32)
    tree = {
        k: ({kk: vv[None] for kk, vv in v.items()} if isinstance(v, dict) else v[None])
        for k, v in exp.items()
    }
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        v = Vault(
            vault_name=name,
            experience_structure=tree,
            rel_dir=str(root),
            vault_uid=uid,
            metadata={"environment": name},
        )
        v.write(
            TrajectoryBufferState(experience=tree, current_index=T, is_full=False),
            source_interval=(0, T),
        )
    return exp
