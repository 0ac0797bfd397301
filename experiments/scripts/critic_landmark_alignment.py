"""Does a trained critic's action gradient point each agent at a landmark? (spread tasks)

Loads a trial's last checkpoint and, at 4,096 states of a dataset with the data's own
actions, takes dQ/da_i per agent, as the 2-D force it asks for: the gradient itself for
OMAR's 2-D action, (right - left, up - down) for mpe2's five components. It prints the
mean cosine between that force and the direction from agent i to its nearest landmark
(read from agent i's part of the state: mpe2 spread observations, landmarks at offset 4),
and how much of the gradient is the same in every state (|mean| / mean |.|).

    python experiments/scripts/critic_landmark_alignment.py TRIAL_DIR DATASET_DIR
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from plcql_ray.core.networks import QEnsemble
from plcql_ray.data.reader import load_arrays
from plcql_ray.runstate import module_state


def main(trial: str, data: str) -> None:
    ckpts = sorted(Path(trial).glob("checkpoint_*"))
    if not ckpts:
        sys.exit(f"{trial}: no checkpoint_* directory")
    st = module_state(ckpts[-1])
    c = {k.split("nets.critic.", 1)[1]: torch.as_tensor(np.asarray(v)) for k, v in st.items()
         if "nets.critic." in k and "critic_target" not in k}
    E, S, H = c["w_s"].shape
    n, A = c["w_a"].shape[1:3]
    if A not in (2, 5):
        sys.exit(f"{trial}: {A} action components per agent; expected 2 (OMAR) or 5 (mpe2)")
    n_layers = len([k for k in c if k.startswith("layers.") and k.endswith(".weight")])
    q = QEnsemble(E, S, n, A, tuple(c[f"layers.{i}.weight"].shape[1] for i in range(n_layers)))
    q.load_state_dict(c)
    arr = load_arrays(data, columns=["state", "actions"])
    idx = np.random.default_rng(0).choice(len(arr["state"]), min(4096, len(arr["state"])),
                                          replace=False)
    a = torch.as_tensor(arr["actions"][idx]).clone().requires_grad_(True)
    q(torch.as_tensor(arr["state"][idx]), a).mean(0).sum().backward()
    g = a.grad.numpy()
    if A == 5:
        g = np.stack([g[..., 2] - g[..., 1], g[..., 4] - g[..., 3]], -1)
    obs = arr["state"][idx].reshape(len(idx), n, -1)
    rel = obs[:, :, 4:4 + 2 * n].reshape(len(idx), n, n, 2)  # landmarks - own position
    nearest = np.linalg.norm(rel, axis=-1).argmin(-1)
    to = rel[np.arange(len(idx))[:, None], np.arange(n)[None], nearest]
    cos = (g * to).sum(-1) / (np.linalg.norm(g, axis=-1) * np.linalg.norm(to, axis=-1) + 1e-9)
    const = np.linalg.norm(g.mean(0), axis=-1).mean() / np.linalg.norm(g, axis=-1).mean()
    print(f"{Path(trial).name}: cos(force asked, to nearest landmark) {cos.mean():+.2f}  "
          f"state-independent share {const:.2f}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
