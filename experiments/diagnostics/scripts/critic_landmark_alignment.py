"""Does a trained critic's action gradient point each agent at a landmark? (spread tasks)

Loads a trial's last checkpoint and, at 4,096 states of a dataset with the data's own
actions, takes dQ/da_i per agent, as the 2-D force it asks for: the gradient itself for
OMAR's 2-D action, (right - left, up - down) for mpe2's five components. It prints the
mean cosine between that force and the direction from agent i to its nearest landmark
(read from agent i's part of the state: mpe2 spread observations, landmarks at offset 4),
and how much of the gradient is the same in every state (|mean| / mean |.|).

    python experiments/diagnostics/scripts/critic_landmark_alignment.py TRIAL_DIR DATASET_DIR
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from critic_action_gradient import load_critic  # this folder's sibling script

from plcql_ray.data.reader import load_arrays


def main(trial: str, data: str) -> None:
    q = load_critic(trial)
    n, A = q.n_agents, q.act_dim
    if A not in (2, 5):
        sys.exit(f"{trial}: {A} action components per agent; expected 2 (OMAR) or 5 (mpe2)")
    arr = load_arrays(data, columns=["state", "actions"])
    idx = np.random.default_rng(0).choice(
        len(arr["state"]), min(4096, len(arr["state"])), replace=False
    )
    a = torch.as_tensor(arr["actions"][idx]).clone().requires_grad_(True)
    q(torch.as_tensor(arr["state"][idx]), a).mean(0).sum().backward()
    g = a.grad.numpy()
    if A == 5:
        g = np.stack([g[..., 2] - g[..., 1], g[..., 4] - g[..., 3]], -1)
    obs = arr["state"][idx].reshape(len(idx), n, -1)
    rel = obs[:, :, 4 : 4 + 2 * n].reshape(len(idx), n, n, 2)  # landmarks - own position
    nearest = np.linalg.norm(rel, axis=-1).argmin(-1)
    to = rel[np.arange(len(idx))[:, None], np.arange(n)[None], nearest]
    cos = (g * to).sum(-1) / (np.linalg.norm(g, axis=-1) * np.linalg.norm(to, axis=-1) + 1e-9)
    const = np.linalg.norm(g.mean(0), axis=-1).mean() / np.linalg.norm(g, axis=-1).mean()
    print(
        f"{Path(trial).name}: cos(force asked, to nearest landmark) {cos.mean():+.2f}  "
        f"state-independent share {const:.2f}"
    )


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
