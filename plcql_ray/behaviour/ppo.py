"""Behaviour policies for vectorised discrete tasks (SMAX): MAPPO-style PPO.

Why not the TD3 trainer (``trainer.py``): it steps one environment at a time, and one
SMAX battle steps at about 700 env steps/s on the 2-core machine (JAX dispatch per
step), while 64 battles step together at about 17,000 env steps/s (both measured, see
``plcql_ray.envs.smax.SMAXVecEnv``). An on-policy learner consumes exactly such batched
rollouts, and PPO with a centralised value is the recipe known to work on SMAC-style
micromanagement (MAPPO; JaxMARL's SMAX baselines). It also respects the legal-action
masks by construction: actions are sampled from, and log-probabilities taken under, the
masked softmax.

The team: per-agent categorical actors (``core.networks.DiscreteActors``, the layout
``TeamPolicy`` stores) on each agent's own observation, and one value V(s) on the
global state (the reward is the team's). Rollouts of ``num_envs`` x ``rollout_steps``
env steps; GAE; clipped surrogate with an entropy bonus; the end of a battle (a win, a
loss or the time limit) ends the return. Snapshots of the actors are evaluated along
the way on separate battles with the same vectorised loop (sampling, as the behaviour
acts), which gives the pipeline what it picks expert, medium and medium-replay from.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch.nn import functional as F

from plcql_ray.behaviour.phases import PhaseResult, Snapshot
from plcql_ray.behaviour.policy import TeamPolicy, per_agent_weights
from plcql_ray.core.networks import MLP, DiscreteActors
from plcql_ray.core.spec import AgentSpec


@dataclass
class PPOSettings:
    """Hyper-parameters of one PPO behaviour-training run."""

    steps: int = 2_000_000  # env steps (battle steps, each acting for every agent)
    num_envs: int = 64
    rollout_steps: int = 64
    epochs: int = 4
    minibatches: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    entropy: float = 0.01
    value_coef: float = 0.5
    lr: float = 5e-4
    max_grad_norm: float = 10.0
    actor_hidden: tuple[int, ...] = (64, 64)
    critic_hidden: tuple[int, ...] = (128, 128)
    # one actor for all agents with an agent-id one-hot input (MAPPO's parameter sharing;
    # learns faster on maps of many alike units). Shipped as per-agent weights: the
    # one-hot's first-layer rows fold into each agent's first bias, the same function.
    share_actor: bool = False
    snapshots: int = 40
    eval_episodes: int = 64  # per snapshot
    final_eval_episodes: int = 200  # expert reference and medium candidates
    start_steps: int = 0  # no uniform warm-up: PPO's first policy is near-uniform
    noise: float = 0.0  # discrete actors sample from their softmax; no extra noise
    seed: int = 0
    threads: int = 1

    def to_dict(self) -> dict:
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
        d["algorithm"] = "ppo"
        return d


# Settings per map; the ones the shipped weights were trained with.
SETTINGS: dict[str, PPOSettings] = {
    "smax/2s3z": PPOSettings(steps=2_000_000),
    "smax/3s_vs_5z": PPOSettings(steps=2_000_000),
    # reaches 1% won (expert return 0.66). Also tried: one shared actor for the five
    # alike marines and 4M steps: 1% won, expert return 0.65 (docs/behaviour-policies.md)
    "smax/5m_vs_6m": PPOSettings(steps=2_000_000),
    "smax/6h_vs_8z": PPOSettings(steps=2_000_000),
}


def _sample(logits: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Categorical samples of masked logits (B, n, K) -> (B, n)."""
    p = torch.softmax(logits, dim=-1)
    return torch.multinomial(p.reshape(-1, p.shape[-1]), 1, generator=gen).reshape(p.shape[:-1])


class PPOTrainer:
    """Trains one team on a task that has ``make_vec_env`` (see the module doc)."""

    def __init__(self, task, settings: PPOSettings, progress: bool = True):
        if not hasattr(task, "make_vec_env"):
            raise ValueError(
                f"task {task.spec.task_id} has no vectorised environment; "
                "PPO behaviour training needs one"
            )
        self.task, self.st, self.progress = task, settings, progress
        torch.set_num_threads(settings.threads)
        torch.manual_seed(settings.seed)
        self.gen = torch.Generator().manual_seed(settings.seed)
        spec = task.spec
        self.spec = AgentSpec.discrete_agents(
            spec.n_agents, spec.state_size, max(spec.obs_sizes), max(spec.num_actions)
        )
        self.actors = DiscreteActors(self.spec, settings.actor_hidden, settings.share_actor)
        self.valid = self.actors.valid.numpy()  # (n, K): each agent's own actions
        self.critic = MLP(spec.state_size, settings.critic_hidden, 1)
        self._eval_env = None
        self.opt = torch.optim.Adam(
            [*self.actors.parameters(), *self.critic.parameters()], lr=settings.lr, eps=1e-5
        )

    def policy(self) -> TeamPolicy:
        ws, bs = per_agent_weights(self.actors.net)
        return TeamPolicy("discrete", ws, bs, valid=self.valid, noise=0.0)

    def evaluate(self, policy: TeamPolicy, episodes: int, seed: int) -> tuple[float, float]:
        """(mean return, win rate) of ``policy`` sampling its actions, on fresh battles."""
        from plcql_ray.envs.rollout import vector_outcomes

        if self._eval_env is None:  # one env for every snapshot: compiled once
            self._eval_env = self.task.make_vec_env(min(episodes, self.st.num_envs), seed)
        r, w, _ = vector_outcomes(self._eval_env, policy.act_batch, episodes, seed)
        return float(r.mean()), float(w.mean())

    def _update(self, buf: dict[str, torch.Tensor]) -> dict[str, float]:
        st = self.st
        N = buf["obs"].shape[0]
        mb = max(1, N // st.minibatches)
        stats = []
        for _ in range(st.epochs):
            perm = torch.randperm(N, generator=self.gen)
            for j in range(0, N, mb):
                i = perm[j : j + mb]
                logits = self.actors(buf["obs"][i], buf["avail"][i])  # (b, n, K)
                logp_all = F.log_softmax(logits, dim=-1)
                logp = logp_all.gather(-1, buf["act"][i].unsqueeze(-1)).squeeze(-1)
                ratio = torch.exp(logp - buf["logp"][i])  # (b, n): one ratio per agent
                adv = buf["adv"][i].unsqueeze(-1)
                surr = torch.min(ratio * adv, ratio.clamp(1 - st.clip, 1 + st.clip) * adv)
                p = logp_all.exp()
                ent = -(p * logp_all.masked_fill(~torch.isfinite(logp_all), 0.0)).sum(-1)
                v = self.critic(buf["state"][i]).squeeze(-1)
                v_loss = F.mse_loss(v, buf["ret"][i])
                loss = -surr.mean() - st.entropy * ent.mean() + st.value_coef * v_loss
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(
                    [*self.actors.parameters(), *self.critic.parameters()], st.max_grad_norm
                )
                self.opt.step()
                stats.append((float(v_loss.detach()), float(ent.detach().mean())))
        v, e = np.mean(stats, axis=0)
        return {"value_loss": float(v), "entropy": float(e)}

    def run(self):
        """The learners' phase as a ``PhaseResult`` (no fixed opponents on SMAX)."""
        from tqdm.auto import tqdm

        st = self.st
        B, T = st.num_envs, st.rollout_steps
        iters = max(1, st.steps // (B * T))
        every = max(1, iters // max(1, st.snapshots))
        rng = np.random.default_rng(st.seed)
        vec = self.task.make_vec_env(B, seed=st.seed)
        o, s, av = vec.reset(st.seed)
        snaps, curve, win_curve = [], [], []
        t0 = time.perf_counter()
        ep_ret, recent_ret, recent_win = np.zeros(B), [], []
        bar = tqdm(
            total=iters * B * T,
            desc=f"{self.task.spec.task_id} ppo",
            unit="step",
            disable=not self.progress,
            mininterval=2.0,
        )

        def snapshot(step: int) -> None:
            pol = self.policy()
            r, w = self.evaluate(pol, st.eval_episodes, seed=int(rng.integers(2**31)))
            snaps.append(Snapshot(step, r, pol))
            curve.append((step, r))
            win_curve.append((step, w))
            bar.set_postfix(eval=f"{r:.3f}", win=f"{w:.2f}")

        for it in range(iters):
            if it % every == 0:
                snapshot(it * B * T)
            keys = ("obs", "avail", "state", "act", "logp", "rew", "done", "val")
            roll = {k: [] for k in keys}
            for _ in range(T):
                ot, avt, stt = (torch.from_numpy(o), torch.from_numpy(av), torch.from_numpy(s))
                with torch.no_grad():
                    logits = self.actors(ot, avt)
                    a = _sample(logits, self.gen)
                    logp = F.log_softmax(logits, -1).gather(-1, a.unsqueeze(-1)).squeeze(-1)
                    val = self.critic(stt).squeeze(-1)
                o, s, av, r, term, trunc, won = vec.step(a.numpy())
                done = term | trunc
                for k, x in (
                    ("obs", ot),
                    ("avail", avt),
                    ("state", stt),
                    ("act", a),
                    ("logp", logp),
                    ("rew", torch.from_numpy(r)),
                    ("done", torch.from_numpy(done.astype(np.float32))),
                    ("val", val),
                ):
                    roll[k].append(x)
                ep_ret += r
                for i in np.flatnonzero(done):
                    recent_ret.append(ep_ret[i])
                    recent_win.append(bool(won[i]))
                    ep_ret[i] = 0.0
            with torch.no_grad():
                last_v = self.critic(torch.from_numpy(s)).squeeze(-1)
            rew, dn, val = (torch.stack(roll[k]) for k in ("rew", "done", "val"))
            adv = torch.zeros_like(rew)
            gae = torch.zeros(B)
            for t in reversed(range(T)):
                nxt = last_v if t == T - 1 else val[t + 1]
                delta = rew[t] + st.gamma * nxt * (1 - dn[t]) - val[t]
                gae = delta + st.gamma * st.gae_lambda * (1 - dn[t]) * gae
                adv[t] = gae
            ret = adv + val
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            flat = {
                k: torch.stack(roll[k]).flatten(0, 1)
                for k in ("obs", "avail", "state", "act", "logp")
            }
            flat.update(adv=adv.flatten(), ret=ret.flatten())
            self._update(flat)
            bar.update(B * T)
            if recent_win:
                bar.set_postfix(
                    train_win=f"{np.mean(recent_win[-200:]):.2f}",
                    ret=f"{np.mean(recent_ret[-200:]):.3f}",
                )
        bar.close()
        snapshot(iters * B * T)
        return PhaseResult(
            snaps, 0, iters * B * T, curve, wall_s=time.perf_counter() - t0, win_curve=win_curve
        )
