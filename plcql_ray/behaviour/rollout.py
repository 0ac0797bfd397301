"""Episode returns of a behaviour policy in a task's real environment (evaluation)."""

from __future__ import annotations

import numpy as np

from plcql_ray.behaviour.policy import TeamPolicy


def pad_obs(agent_ids, obs_sizes, width: int, obs: dict) -> np.ndarray:
    out = np.zeros((len(agent_ids), width), np.float32)
    for i, a in enumerate(agent_ids):
        out[i, : obs_sizes[i]] = obs[a]
    return out


def rollout_returns(task, policy: TeamPolicy, episodes: int, seed: int,
                    opponent: TeamPolicy | None = None, deterministic: bool = False
                    ) -> np.ndarray:
    """Team return of each of ``episodes`` episodes; the first reset is seeded with ``seed``.

    ``opponent``: actors for the task's fixed agents (default: the task's own shipped
    opponents, if it has any).
    """
    spec = task.spec
    rng = np.random.default_rng(seed)
    env = task.make_env()
    opp_ids = tuple(task.opponent_ids)
    if opp_ids and opponent is None:
        opponent = task.opponent_policy()
    out = np.zeros(episodes)
    for e in range(episodes):
        obs, _ = env.reset(seed=seed if e == 0 else None)
        total = 0.0
        while env.agents:
            o = pad_obs(spec.agent_ids, spec.obs_sizes, spec.obs_max, obs)
            legal = task.legal_actions(env, obs)
            a = policy.mean_action(o, legal) if deterministic else policy.act(o, legal, rng)
            if spec.action_kind == "discrete":
                act = {ag: int(a[i]) for i, ag in enumerate(spec.agent_ids)}
            else:
                act = {ag: a[i, : spec.action_sizes[i]] for i, ag in enumerate(spec.agent_ids)}
            if opp_ids:
                sizes = task.opponent_obs_sizes
                oo = pad_obs(opp_ids, sizes, max(sizes), obs)
                ao = opponent.mean_action(oo)
                act.update(task.opponent_env_actions(ao))
            obs, rew, term, trunc, _ = env.step(act)
            total += float(task.team_reward(np.array([rew[x] for x in spec.agent_ids])))
            if all(bool(term[x]) for x in spec.agent_ids) or any(
                    bool(trunc[x]) for x in spec.agent_ids):
                break
        out[e] = total
    env.close()
    return out
