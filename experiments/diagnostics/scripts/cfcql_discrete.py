"""What the side-by-side checks against CFCQL's discrete learners share
(``maicq_against_cfcql.py``, ``awac_iql_against_cfcql.py``): their learners' import from a
checkout of ``discrete/src``, transitions as two-step episodes in their buffer's layout,
their controller's interface on our actors, and gradients recorded in place of their
optimisers' steps."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import torch

from plcql_ray.core.batch import Batch, random_batch
from plcql_ray.core.spec import AgentSpec


def their_learner(src: str, name: str):
    """``learners.<name>``'s module from their checkout (``discrete/src``)."""
    if src not in sys.path:
        sys.path.insert(0, src)
    import importlib

    return importlib.import_module(f"learners.{name}")


def their_args(n: int, K: int, S: int, **kw) -> SimpleNamespace:
    """Their ``args``: sizes, gradient clipping out of reach, no logging."""
    base = dict(
        n_agents=n,
        n_actions=K,
        state_shape=S,
        grad_norm_clip=1e12,
        learner_log_interval=10**9,
        target_update_interval=10**9,
        device="cpu",
        t_max=10**6,
    )
    return SimpleNamespace(**{**base, **kw})


def scheme(S: int, O: int, K: int) -> dict:
    return {"state": {"vshape": S}, "obs": {"vshape": O}, "actions_onehot": {"vshape": (K,)}}


NO_LOGGER = SimpleNamespace(log_stat=lambda *a, **k: None)


def batch_with_illegal_actions(spec: AgentSpec, size: int, seed: int) -> Batch:
    """A random batch whose every transition has a logged next action, and one illegal
    action per agent in a third of the rows (never the data's own)."""
    b = random_batch(spec, size, seed=100 + seed)
    g = torch.Generator().manual_seed(seed)
    n, K = spec.n_agents, spec.n_actions_max
    legal = torch.ones_like(b.legal)
    rows = torch.arange(size) % 3 == 0
    for i in range(n):
        bad = (b.actions[:, i] + 1 + torch.randint(0, K - 1, (size,), generator=g)) % K
        legal[rows, i, bad[rows]] = False
    fields = dict(
        legal=legal,
        next_legal=torch.ones_like(legal),
        has_next=torch.ones(size, dtype=torch.bool),
    )
    return Batch(**{**b.__dict__, **fields})


def episodes(b: Batch) -> dict[str, torch.Tensor]:
    """Each transition as a two-step episode (s with a, s' with the data's a'), in their
    buffer's layout."""

    def two(x, y):
        return torch.stack([x, y], dim=1)

    return {
        "state": two(b.state, b.next_state),
        "obs": two(b.obs, b.next_obs),
        "actions": two(b.actions, b.next_actions)[..., None],
        "avail_actions": two(b.legal, b.next_legal).long(),
        "reward": two(b.reward, torch.zeros_like(b.reward))[..., None],
        "terminated": two(b.terminated, torch.zeros_like(b.terminated))[..., None],
        "filled": torch.ones((b.size, 2, 1)),
    }


class OurActors:
    """Their controller's interface on our actors: at step 0 (o) and 1 (o') the agents'
    action probabilities (illegal actions at 0, as their ``mask_before_softmax``)."""

    def __init__(self, actor, b: Batch):
        self.actor, self.b = actor, b

    def parameters(self):
        return self.actor.parameters()

    def init_hidden(self, bs: int) -> None:
        pass

    def forward(self, batch, t: int) -> torch.Tensor:
        obs, legal = (self.b.obs, self.b.legal) if t == 0 else (self.b.next_obs, self.b.next_legal)
        return torch.softmax(self.actor(obs, legal), -1)


def record_instead_of_step(opt, params, into: dict, name: str) -> None:
    """Replace ``opt.step`` by one that records ``params``' gradients (None as zeros) and
    leaves the weights as they are."""
    params = list(params)

    def step(*a, **k):
        into[name] = grads(params)

    opt.step = step


def grads(params) -> list[torch.Tensor]:
    return [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in params]


def relative(ours: list[torch.Tensor], theirs: list[torch.Tensor]) -> float:
    """Largest element-wise difference over the largest entry of theirs."""
    assert len(ours) == len(theirs), (len(ours), len(theirs))
    num = max(float((x - y).abs().max()) for x, y in zip(ours, theirs))
    return num / max(float(y.abs().max()) for y in theirs)
