"""Files in other projects' dataset layouts, written for the converter tests."""

from __future__ import annotations

import h5py
import numpy as np


def smac_file(path, lengths=(5, 3, 4), T1=6, n=2, O=5, S=7, K=4, terminated=(1, 0, 1),
               seed=0):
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
    data = dict(state=rng.normal(size=(E, T1, S)).astype(np.float32),
                obs=rng.normal(size=(E, T1, n, O)).astype(np.float32), actions=acts,
                avail_actions=avail, reward=rng.normal(size=(E, T1, 1)).astype(np.float32),
                terminated=term, filled=filled)
    with h5py.File(path, "w") as f:
        for k, v in data.items():
            f.create_dataset(k, data=v)
    return data
