"""Scripted behaviour for spread with many agents: a PD controller per agent, no training.

TD3 did not learn ``mpe/spread-n12`` in 100k env steps, with per-agent actors or with one
shared actor (docs/behaviour-policies.md): with 12 agents the team reward moves little
with any one agent's action. Offline datasets need a behaviour whose quality is known
and adjustable, not necessarily a learned one (D4RL's maze2d data comes from a scripted
waypoint controller the same way). Here agent i steers to landmark i with a
proportional-derivative law on its own observation:

    f = g (kp * (landmark_i - position) - kd * velocity)      (per axis, 2-D)

mpe2's continuous spread action is five components in [0, 1] (no-op, left, right, down,
up), and the force is (right - left, up - down). Each pushing component is
``0.5 (1 + tanh(+-f - bias))``, so the net force is an odd, saturating function of f
and every component rests near 0 (``bias`` 3: 0.0025). That is a *linear* actor with a
tanh squash, i.e. exactly ``TeamPolicy`` with one layer: the bundle stores the
controller as ordinary actor weights, so datasets, references and evaluation use the
same code as for trained behaviour, with the same exploration noise.

The gain g sets the quality: ``expert`` is g = 1; ``medium`` is the g (found by
bisection) whose return is half way between random and expert (normalised 50);
``medium-replay`` mimics a learner's history until medium: a uniform-random warm-up,
then controllers at gains rising in equal steps to medium's, each acting for an equal
share of the steps.
"""

from __future__ import annotations

import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from plcql_ray.behaviour.policy import TeamPolicy
from plcql_ray.behaviour.rollout import rollout_returns
from plcql_ray.behaviour.store import save_bundle
from plcql_ray.core.config import ConfigError
from plcql_ray.core.spec import normalised_score

# mpe2 simple_spread observation: [vel (2), pos (2), landmarks - pos (2N), ...]
_VEL, _LANDMARKS = 0, 4
# action components pushing each axis (negative, positive): (left, right), (down, up)
_AXES = ((1, 2), (3, 4))


@dataclass
class ScriptedSettings:
    """The controller's gains and how the qualities are drawn from it."""

    kp: float = 30.0  # position gain (force per unit distance, before the tanh)
    kd: float = 10.0  # velocity damping gain
    bias: float = 3.0  # every component's rest output: 0.5 (1 + tanh(-bias))
    noise: float = 0.1  # exploration noise, fraction of half the action range (as TD3's)
    start_steps: int = 5_000  # medium-replay: uniform-random warm-up steps
    replay_levels: int = 9  # medium-replay: controllers at rising gains after the warm-up
    replay_steps: int = 45_000  # medium-replay: env steps the controllers act for, in all
    reference_episodes: int = 1000  # random and expert references
    search_episodes: int = 200  # each bisection step of the medium gain
    search_steps: int = 8
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def spread_n_agents(task) -> int:
    """The spread task's agent count, or a clear error for any other task."""
    m = re.fullmatch(r"mpe/spread(?:-omar)?(?:-n(\d+))?", task.spec.task_id)
    if not m:
        raise ConfigError(
            f"the scripted behaviour is for mpe/spread[-omar][-nN] (continuous), "
            f"not {task.spec.task_id!r}"
        )
    return int(m[1]) if m[1] else 3


def spread_controller(task, gain: float, st: ScriptedSettings) -> TeamPolicy:
    """Agent i steers to landmark i with gain ``gain`` x (kp, kd): one linear tanh layer.

    mpe2's five components: weights (n, O, 5), biases (n, 1, 5) at -bias, each axis's
    force split over its two pushing components. OMAR's 2-D force in [-1, 1]^2
    (``mpe/spread-omar[-nN]``): weights (n, O, 2), biases 0, the force per axis
    ``tanh(gain (kp rel - kd vel))`` directly (odd, saturating, 0 at rest)."""
    n = spread_n_agents(task)
    spec = task.spec
    O, A = max(spec.obs_sizes), max(spec.action_sizes)
    if _LANDMARKS + 2 * n > O or A not in (2, 5):
        raise ConfigError(
            f"{spec.task_id}: expected mpe2 spread's observation layout "
            f"(at least {_LANDMARKS + 2 * n} entries) and 5 action components "
            f"or a 2-D force, got {O} entries and {A} components"
        )
    W = np.zeros((n, O, A), np.float32)
    B = np.full((n, 1, A), -st.bias if A == 5 else 0.0, np.float32)
    for i in range(n):
        for ax, (neg, pos) in enumerate(_AXES):
            rel, vel = _LANDMARKS + 2 * i + ax, _VEL + ax
            pushes = ((pos, 1.0), (neg, -1.0)) if A == 5 else ((ax, 1.0),)
            for comp, sign in pushes:
                W[i, rel, comp] = sign * gain * st.kp
                W[i, vel, comp] = -sign * gain * st.kd
    low, high = spec.padded_bounds()
    return TeamPolicy("continuous", [W], [B], low, high, noise=st.noise)


def scripted_behaviour(
    task_id: str, out_dir: Path, st: ScriptedSettings | None = None, log=print
) -> Path:
    """Measure the references, find medium's gain, write the bundle (as ``train_behaviour``
    does for a trained one)."""
    from plcql_ray.envs import get_task

    st = st or ScriptedSettings()
    task = get_task(task_id)
    spread_n_agents(task)
    if task.spec.action_kind != "continuous":
        raise ConfigError(
            f"the scripted behaviour needs continuous actions, {task_id!r} has discrete ones"
        )
    t0 = time.perf_counter()

    def measure(gain: float | None, episodes: int, seed: int) -> float:
        pol = None if gain is None else spread_controller(task, gain, st)
        return float(rollout_returns(task, pol, episodes, seed).mean())

    spec_random = task.spec.reference_returns.get("random")
    rand = (
        float(spec_random)
        if spec_random is not None
        else measure(None, st.reference_episodes, st.seed)
    )
    expert = measure(1.0, st.reference_episodes, st.seed + 1)
    if expert <= rand:
        raise RuntimeError(
            f"{task_id}: the controller ({expert:.2f}) is not better than "
            f"random ({rand:.2f}); raise kp"
        )
    lo, hi, cands = 0.0, 1.0, []
    for _ in range(st.search_steps):  # normalised return rises with the gain
        g = 0.5 * (lo + hi)
        r = measure(g, st.search_episodes, st.seed + 2)
        cands.append({"gain": g, "return": r, "normalised": normalised_score(r, rand, expert)})
        lo, hi = (g, hi) if cands[-1]["normalised"] < 50 else (lo, g)
    best = min(cands, key=lambda c: abs(c["normalised"] - 50))
    g_med = best["gain"]
    medium = measure(g_med, st.reference_episodes // 2, st.seed + 3)

    arrays = {
        **spread_controller(task, 1.0, st).to_arrays("expert"),
        **spread_controller(task, g_med, st).to_arrays("medium"),
    }
    schedule = [{"policy": "random", "steps": int(st.start_steps)}]
    share = st.replay_steps // st.replay_levels
    for j in range(st.replay_levels):
        g = g_med * (j + 1) / st.replay_levels
        arrays.update(spread_controller(task, g, st).to_arrays(f"r{j}"))
        schedule.append({"policy": f"r{j}", "gain": g, "steps": int(share)})
    wall = time.perf_counter() - t0
    meta = {
        "task": task_id,
        "trainer": (
            "plcql_ray.behaviour.scripted (no training: agent i steers to landmark "
            "i with a PD law on its observation, a linear tanh actor)"
        ),
        "scripted": True,
        "settings": st.to_dict(),
        "noise": st.noise,
        "train_wall_s": round(wall, 1),
        "curve": [[0, round(c["return"], 4)] for c in cands],
        "expert": {"step": 0, "gain": 1.0, "return": expert, "episodes": st.reference_episodes},
        "medium": {
            "step": 0,
            "gain": g_med,
            "return": medium,
            "normalised": normalised_score(medium, rand, expert),
            "episodes": st.reference_episodes // 2,
            "candidates": cands,
        },
        "medium_replay": {
            "schedule": schedule,
            "transitions": int(sum(x["steps"] for x in schedule)),
        },
        "reference_returns": {
            "random": rand,
            "expert": expert,
            "random_episodes": st.reference_episodes,
            "expert_episodes": st.reference_episodes,
        },
        "packages": task.package_versions(),
    }
    path = save_bundle(task_id, meta, arrays, out_dir)
    log(
        f"{task_id}: random {rand:.2f}  medium {medium:.2f} (gain {g_med:.3f}, normalised "
        f"{meta['medium']['normalised']:.1f})  expert {expert:.2f}  medium-replay "
        f"{meta['medium_replay']['transitions']} steps  {wall:.0f} s -> {path}.npz/.json"
    )
    return path
