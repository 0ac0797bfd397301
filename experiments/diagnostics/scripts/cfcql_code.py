"""CFCQL's published continuous learner (thu-rllab/CFCQL, ``MATD3CC``), imported from a
checkout and built with the flags of `main.py --cql --cf_cql --central_critic`: what
``cfcql_code_on_dataset.py`` trains and ``cfcql_code_timing.py`` times. Their code is
only imported, never copied into the project."""

from __future__ import annotations

import sys
import types


def load_matd3cc(src: str):
    """Their class from the checkout's ``continuous/`` directory ``src``, with their
    logger import and unconditional ``.cuda()`` calls neutralised for a CPU run."""
    import torch

    sys.modules["tensorboard_logger"] = types.SimpleNamespace(
        configure=lambda *a, **k: None, log_value=lambda *a, **k: None
    )
    if src not in sys.path:
        sys.path.insert(0, src)
    torch.Tensor.cuda = lambda self, *a, **k: self
    from algorithms.maddpg_cc import MATD3CC  # their class, unchanged

    return MATD3CC


def build_matd3cc(
    src: str,
    n: int,
    obs: int,
    act: int,
    lr: float = 0.01,
    alpha: float = 1.0,
    batch: int = 1024,
    **flags,
):
    """A CPU ``MATD3CC`` for n agents with ``obs`` observation and ``act`` action entries:
    gamma 0.95, tau 0.01, hidden 64, 10 sampled actions, counterfactual CQL, central
    critic (CFCQL's MPE settings); ``flags`` replace any of their constructor's flags
    (``cf_cql=False``: their MACQL)."""
    MATD3CC = load_matd3cc(src)
    settings = dict(
        agent_init_params={
            "num_in_pol": obs,
            "num_out_pol": [act] * n,
            "num_in_critic": n * (obs + act),
            "num_agent": n,
        },
        alg_types=["td3"] * n,
        gamma=0.95,
        tau=0.01,
        lr=lr,
        hidden_dim=64,
        discrete_action=False,
        gaussian_noise_std=0.1,
        agent_max_actions=[1.0] * n,
        cql=True,
        cql_alpha=alpha,
        lse_temp=1.0,
        num_sampled_actions=10,
        cql_sample_noise_level=0.2,
        omar=False,
        batch_size=batch,
        env_id="simple_spread",
        logging_interval=10**9,
        no_log=True,
        cf_cql=True,
        soft_q=True,
        action_noise_scale=0.05,
        cf_omar=True,
        cf_tau=1.0,
        no_action_reg=False,
        bc_tau=0.0,
        sample_action_class="1-1-1",
        beta_action_noise=1e-5,
        cf_pol=True,
        cf_target=False,
    )
    learner = MATD3CC(**{**settings, **flags})
    learner.prep_training(device="cpu")
    return learner


def copy_twin_critic(twins, ours, state_dim: int, n: int, act: int, norm=None) -> None:
    """A twin critic ``twins`` = ((first, hidden, out) of Q1, the same of Q2), each a
    ``Linear`` on [state, a_1, ..., a_n], into our E = 2 ``QEnsemble`` ``ours`` (its state
    block, the agents' action blocks, the hidden and output layers); ``norm``: the input
    BatchNorm the two share, into our shared batch-statistics scale and shift."""
    import torch

    with torch.no_grad():
        for j, (f1, f2, f3) in enumerate(twins):
            w = f1.weight.T  # (state_dim + n act, H)
            ours.w_s[j].copy_(w[:state_dim])
            ours.w_a[j].copy_(w[state_dim:].reshape(n, act, -1))
            ours.b1[j, 0].copy_(f1.bias)
            ours.layers[0].weight[j].copy_(f2.weight.T)
            ours.layers[0].bias[j, 0].copy_(f2.bias)
            ours.layers[1].weight[j].copy_(f3.weight.T)
            ours.layers[1].bias[j, 0].copy_(f3.bias)
        if norm is not None:
            ours.bn_s_weight.copy_(norm.weight[:state_dim])
            ours.bn_s_bias.copy_(norm.bias[:state_dim])
            ours.bn_a_weight.copy_(norm.weight[state_dim:].reshape(n, act))
            ours.bn_a_bias.copy_(norm.bias[state_dim:].reshape(n, act))
