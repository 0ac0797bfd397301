"""The methods compared, by name: ``--variant`` / ``variant:`` picks one
(``core.variants`` for PLCQL and its ablations, ``core.baselines`` for the baselines with
losses of their own)."""

from __future__ import annotations

from plcql_ray.core.baselines import AWAC, IQL, MAICQ, OMAR, JointCQL
from plcql_ray.core.variants import EveryK, FixedK, ParPolicyK, Variant

# TD3+BC's published settings (Fujimoto & Gu, 2021): target smoothing 0.2 clipped at 0.5
# (fractions of the half-range), the actors and targets every second critic step, tau
# 0.005, learning rates 3e-4, no actor regulariser or gradient clipping; alpha 2.5
# (actor_bc = 1 / alpha)
TD3BC_SETTINGS = (
    ("target_noise", 0.2),
    ("target_noise_clip", 0.5),
    ("policy_delay", 2),
    ("tau", 0.005),
    ("critic_lr", 3e-4),
    ("actor_lr", 3e-4),
    ("actor_reg", 0.0),
    ("max_grad_norm", None),
)

METHODS: dict[str, Variant] = {
    "plcql": ParPolicyK(min_ensemble=2),
    "plcql-w1": ParPolicyK(uncertainty_weight=False),
    "fixed-k": FixedK(),
    "k-n": Variant(),
    "spacql": EveryK(min_ensemble=2),
    "cfcql": Variant(default_ensemble=2),  # CFCQL's twin Q
    # the baselines (docs/algorithm.md, "Baselines")
    "macql": JointCQL(),
    "omar": OMAR(),
    "awac": AWAC(),
    "iql": IQL(),
    "maicq": MAICQ(),
    # MA-TD3+BC: twin Q, every agent's next action from the target actors, no penalty,
    # TD3+BC's actor with alpha 2.5 (actor_bc = 1 / alpha) and its published settings;
    # actor_bc 0 is MA-TD3
    "ma-td3bc": Variant(default_ensemble=2, penalty=False, actor_bc=0.4, settings=TD3BC_SETTINGS),
    # the same with CFCQL's settings (smoothing, delay, tau, regulariser, clipping)
    "ma-td3bc-cfcql": Variant(default_ensemble=2, penalty=False, actor_bc=0.4),
    "bc": Variant(default_ensemble=1, penalty=False, critic=False),
}
VARIANTS = tuple(METHODS)
