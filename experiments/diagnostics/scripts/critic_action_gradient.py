"""Where a trained critic's action gradient points, on a 5-component mpe2 MPE task.

mpe2's continuous MPE action is five components in [0, 1] (no-op, left, right, down,
up); the env moves an agent by (right - left, up - down) only. This script loads a
trial's last checkpoint, evaluates the critic ensemble at 4,096 states of a dataset
with the data's own actions, with every component at 1, and with uniform actions, and
splits dQ/da per agent into the *force* directions the env acts on and the *null*
directions it ignores (left + right, down + up; and the no-op). It also prints how the
data's left/right components go together.

    python experiments/diagnostics/scripts/critic_action_gradient.py TRIAL_DIR DATASET_DIR

(docs/results.md: on the 5-D spread-omar the null gradient was positive and larger than
the force gradient, and Q at all-ones above Q at the data's actions.)
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from plcql_ray.core.networks import QEnsemble
from plcql_ray.data.reader import load_arrays
from plcql_ray.runstate import module_state


def load_critic(trial: str) -> QEnsemble:
    """The online Q ensemble of a trial's last checkpoint (read as plain data)."""
    ckpts = sorted(Path(trial).glob("checkpoint_*"))
    if not ckpts:
        sys.exit(f"{trial}: no checkpoint_* directory")
    st = module_state(ckpts[-1])
    c = {
        k.split("nets.critic.", 1)[1]: torch.as_tensor(np.asarray(v))
        for k, v in st.items()
        if "nets.critic." in k and "critic_target" not in k
    }
    E, S, H = c["w_s"].shape
    n, A = c["w_a"].shape[1:3]
    hidden = tuple(
        c[f"layers.{i}.weight"].shape[1]
        for i in range(len([k for k in c if k.startswith("layers.") and k.endswith(".weight")]))
    )
    q = QEnsemble(E, S, n, A, hidden)
    q.load_state_dict(c)
    return q


def main(trial: str, data: str) -> None:
    q = load_critic(trial)
    A = q.act_dim
    if A != 5:
        sys.exit(f"{trial}: the critic takes {A} action components per agent, not mpe2's 5")
    arr = load_arrays(data, columns=["state", "actions"])
    rng = np.random.default_rng(0)
    idx = rng.choice(len(arr["state"]), min(4096, len(arr["state"])), replace=False)
    s = torch.as_tensor(arr["state"][idx])
    a = torch.as_tensor(arr["actions"][idx])
    flat = arr["actions"].reshape(-1, A)
    print(
        f"data: corr(left, right) {np.corrcoef(flat[:, 1], flat[:, 2])[0, 1]:.2f}  "
        f"corr(down, up) {np.corrcoef(flat[:, 3], flat[:, 4])[0, 1]:.2f}  "
        f"mean left + right {(flat[:, 1] + flat[:, 2]).mean():.2f}  "
        f"P(left > 0.9 and right > 0.9) {np.mean((flat[:, 1] > 0.9) & (flat[:, 2] > 0.9)):.3f}"
    )
    torch.manual_seed(0)
    for name, x in (
        ("data actions", a),
        ("all ones", torch.ones_like(a)),
        ("uniform", torch.rand_like(a)),
    ):
        x = x.clone().requires_grad_(True)
        Q = q(s, x)
        Q.mean(0).sum().backward()
        g = x.grad  # (B, n, 5)
        force = torch.stack([g[..., 2] - g[..., 1], g[..., 4] - g[..., 3]], -1) / 2**0.5
        null = torch.stack([g[..., 2] + g[..., 1], g[..., 4] + g[..., 3]], -1) / 2**0.5
        print(
            f"{name:13s} Q {Q.mean():7.2f}  |dQ/da| force {force.norm(dim=-1).mean():.3f}  "
            f"null {null.norm(dim=-1).mean():.3f}  mean null component {null.mean():+.3f}  "
            f"no-op {g[..., 0].mean():+.3f}"
        )


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
