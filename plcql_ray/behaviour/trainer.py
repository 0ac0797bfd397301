"""Compact online trainer for the behaviour policies (TD3 with a centralised critic).

Why not RLlib: measured on this 2-core machine (docs/behaviour-policies.md), RLlib's PPO
samples ~360 env steps/s on mpe/spread and after 5 minutes is a third of the way from
random to the expert level; an on-policy learner needs millions of steps for MPE and
MaMuJoCo, i.e. many hours per task here. This off-policy trainer reuses the core's
batched networks (per-agent actors in one matmul, twin critics in one ``QEnsemble``)
and reaches the quality levels in minutes per task.

One *team* is a group of agents trained together: per-agent deterministic actors
(continuous: tanh into the bounds; discrete: Gumbel-softmax straight-through, as in
MADDPG for discrete MPE) and twin centralised critics Q(s, a_team) on the task's global
state. The learning agents form one team; tasks with fixed opponents (tag's prey,
world's good agents) first co-train an opponent team alongside, freeze it, and then
train fresh learners against the frozen opponents; only that second phase produces the
medium/medium-replay/expert snapshots, so every dataset sees the same fixed opponents.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch.nn import functional as F

from plcql_ray.behaviour.phases import PhaseResult, Snapshot
from plcql_ray.behaviour.policy import TeamPolicy, per_agent_weights
from plcql_ray.behaviour.rollout import rollout_returns
from plcql_ray.core.networks import ContinuousActors, DiscreteActors, QEnsemble
from plcql_ray.core.spec import AgentSpec
from plcql_ray.envs.rollout import TaskEnv


@dataclass
class TrainSettings:
    """Hyper-parameters of one behaviour-training run (per task family in ``SETTINGS``)."""

    steps: int = 100_000  # env steps of the learners' phase
    opponent_steps: int = 0  # env steps co-training the fixed opponents first (0: none)
    start_steps: int = 5_000  # uniform-random warm-up steps of each phase
    batch: int = 256
    gamma: float = 0.95
    tau: float = 0.01
    lr_actor: float = 1e-3
    lr_critic: float = 1e-3
    actor_hidden: tuple[int, ...] = (64, 64)
    critic_hidden: tuple[int, ...] = (128, 128)
    # one actor for all agents with an agent-id input (parameter sharing: every agent's
    # experience trains it; what makes many alike agents learnable); shipped per agent
    share_actor: bool = False
    noise: float = 0.1  # exploration noise, fraction of half the action range
    target_noise: float = 0.2
    noise_clip: float = 0.5
    policy_delay: int = 2
    update_every: int = 2  # env steps between updates ...
    updates_per_round: int = 1  # ... and updates each time
    snapshots: int = 40  # evaluated snapshots over the learners' phase
    eval_episodes: int = 10
    final_eval_episodes: int = 100  # expert reference and medium candidates
    seed: int = 0
    threads: int = 1

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


# Settings per task family; the ones the shipped weights were trained with.
SETTINGS: dict[str, TrainSettings] = {
    "mpe/spread": TrainSettings(steps=100_000),
    "mpe/spread-discrete": TrainSettings(steps=100_000),
    "mpe/tag": TrainSettings(steps=100_000, opponent_steps=60_000),
    "mpe/tag-omar": TrainSettings(steps=100_000, opponent_steps=60_000),
    "mpe/world": TrainSettings(steps=100_000, opponent_steps=50_000),
    "mpe/world-omar": TrainSettings(steps=100_000, opponent_steps=50_000),
    "mamujoco/halfcheetah-2x3": TrainSettings(
        steps=150_000,
        start_steps=10_000,
        gamma=0.99,
        tau=0.005,
        lr_actor=3e-4,
        lr_critic=3e-4,
        critic_hidden=(256, 256),
        update_every=1,
        snapshots=40,
        eval_episodes=3,
        final_eval_episodes=100,
    ),
    "mamujoco/halfcheetah-6x1": TrainSettings(
        steps=150_000,
        start_steps=10_000,
        gamma=0.99,
        tau=0.005,
        lr_actor=3e-4,
        lr_critic=3e-4,
        critic_hidden=(256, 256),
        update_every=1,
        snapshots=40,
        eval_episodes=3,
        final_eval_episodes=100,
    ),
}


@dataclass
class Team:
    """Agents trained together, with their spaces (built from the env)."""

    agent_ids: tuple[str, ...]
    obs_sizes: tuple[int, ...]
    spec: AgentSpec
    low: np.ndarray | None = None  # (n, A) padded
    high: np.ndarray | None = None
    valid: np.ndarray | None = None  # (n, K)

    @classmethod
    def from_env(cls, env, agent_ids, state_dim: int) -> Team:
        import gymnasium as gym

        spaces = [env.action_space(a) for a in agent_ids]
        obs_sizes = tuple(int(env.observation_space(a).shape[0]) for a in agent_ids)
        n, O = len(agent_ids), max(obs_sizes)
        if all(isinstance(s, gym.spaces.Discrete) for s in spaces):
            nums = tuple(int(s.n) for s in spaces)
            valid = np.zeros((n, max(nums)), bool)
            for i, k in enumerate(nums):
                valid[i, :k] = True
            return cls(
                tuple(agent_ids),
                obs_sizes,
                AgentSpec(n, state_dim, O, True, num_actions=nums),
                valid=valid,
            )
        sizes = tuple(int(s.shape[0]) for s in spaces)
        A = max(sizes)
        low, high = np.zeros((n, A), np.float32), np.zeros((n, A), np.float32)
        for i, s in enumerate(spaces):
            low[i, : sizes[i]], high[i, : sizes[i]] = s.low, s.high
        spec = AgentSpec(
            n,
            state_dim,
            O,
            False,
            A,
            tuple(map(tuple, low.tolist())),
            tuple(map(tuple, high.tolist())),
            sizes,
        )
        return cls(tuple(agent_ids), obs_sizes, spec, low, high)

    @property
    def discrete(self) -> bool:
        return self.spec.discrete

    def random_action(self, rng: np.random.Generator) -> np.ndarray:
        if self.discrete:
            return np.array([rng.integers(k) for k in self.spec.num_actions], np.int64)
        return rng.uniform(self.low, self.high).astype(np.float32)


class TeamLearner:
    """TD3 for one team: actors, twin critics, targets, replay buffer."""

    def __init__(self, team: Team, st: TrainSettings, capacity: int, generator: torch.Generator):
        self.team, self.st, self.gen = team, st, generator
        spec = team.spec
        if team.discrete:
            self.actors = DiscreteActors(spec, st.actor_hidden, st.share_actor)
        else:
            self.actors = ContinuousActors(spec, st.actor_hidden, st.share_actor)
        self.critic = QEnsemble(
            2, spec.state_dim, spec.n_agents, spec.critic_action_dim, st.critic_hidden
        )
        self.actors_t, self.critic_t = copy.deepcopy(self.actors), copy.deepcopy(self.critic)
        for p in [*self.actors_t.parameters(), *self.critic_t.parameters()]:
            p.requires_grad_(False)
        self.opt_a = torch.optim.Adam(self.actors.parameters(), lr=st.lr_actor, foreach=True)
        self.opt_c = torch.optim.Adam(self.critic.parameters(), lr=st.lr_critic, foreach=True)
        n, O, S = spec.n_agents, spec.obs_dim, spec.state_dim
        A = 1 if team.discrete else spec.act_dim
        adt = np.int64 if team.discrete else np.float32
        self.buf = {
            "s": np.zeros((capacity, S), np.float32),
            "o": np.zeros((capacity, n, O), np.float32),
            "a": np.zeros((capacity, n, A), adt),
            "r": np.zeros(capacity, np.float32),
            "s2": np.zeros((capacity, S), np.float32),
            "o2": np.zeros((capacity, n, O), np.float32),
            "d": np.zeros(capacity, np.float32),
        }
        self.size, self.updates = 0, 0
        if not team.discrete:
            lo, hi, mask = spec.bounds()
            self.low, self.high, self.mask = lo, hi, mask
            self.half = 0.5 * (hi - lo)

    # -- acting ---------------------------------------------------------------------------
    def act(self, o: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        with torch.no_grad():
            x = torch.from_numpy(o)[None]
            if self.team.discrete:
                logits = self.actors(x)[0].numpy()
                z = logits - logits.max(axis=1, keepdims=True)
                p = np.exp(z)
                p /= p.sum(axis=1, keepdims=True)
                u = rng.random((p.shape[0], 1))
                return np.minimum((np.cumsum(p, axis=1) < u).sum(axis=1), p.shape[1] - 1).astype(
                    np.int64
                )
            a = self.actors(x)[0][0].numpy()
        a = a + self.st.noise * self.half.numpy() * rng.standard_normal(a.shape)
        return np.clip(a, self.team.low, self.team.high).astype(np.float32)

    def add(self, s, o, a, r, s2, o2, d) -> None:
        i = self.size
        b = self.buf
        b["s"][i], b["o"][i], b["r"][i], b["s2"][i], b["o2"][i], b["d"][i] = s, o, r, s2, o2, d
        b["a"][i] = a.reshape(b["a"].shape[1:])
        self.size += 1

    def policy(self) -> TeamPolicy:
        """The current actors as a NumPy behaviour policy."""
        ws, bs = per_agent_weights(self.actors.net)
        if self.team.discrete:
            return TeamPolicy("discrete", ws, bs, valid=self.team.valid)
        return TeamPolicy("continuous", ws, bs, self.team.low, self.team.high, noise=self.st.noise)

    # -- learning -------------------------------------------------------------------------
    def _critic_actions(self, a: torch.Tensor) -> torch.Tensor:
        if self.team.discrete:
            return F.one_hot(a[..., 0], self.team.spec.n_actions_max).float()
        return a

    def _gumbel(self, logits: torch.Tensor) -> torch.Tensor:
        u = torch.rand(logits.shape, generator=self.gen).clamp_(1e-10, 1.0)
        y = F.softmax(logits - torch.log(-torch.log(u)), dim=-1)
        hard = F.one_hot(y.argmax(-1), y.shape[-1]).float()
        return hard + y - y.detach()

    def update(self) -> dict[str, float]:
        st = self.st
        idx = torch.randint(0, self.size, (st.batch,), generator=self.gen).numpy()
        t = {k: torch.from_numpy(v[idx]) for k, v in self.buf.items()}
        with torch.no_grad():
            if self.team.discrete:
                a2 = self._gumbel(self.actors_t(t["o2"])).detach()
            else:
                a2 = self.actors_t(t["o2"])[0]
                eps = torch.randn(a2.shape, generator=self.gen) * st.target_noise
                eps = eps.clamp(-st.noise_clip, st.noise_clip) * self.half
                a2 = torch.max(torch.min(a2 + eps, self.high), self.low) * self.mask
            q2 = self.critic_t(t["s2"], a2).min(dim=0).values
            y = t["r"] + st.gamma * (1.0 - t["d"]) * q2
        q = self.critic(t["s"], self._critic_actions(t["a"]))
        loss_c = F.mse_loss(q, y.expand_as(q))
        self.opt_c.zero_grad(set_to_none=True)
        loss_c.backward()
        self.opt_c.step()
        out = {"critic_loss": float(loss_c.detach())}
        self.updates += 1
        if self.updates % st.policy_delay == 0:
            if self.team.discrete:
                logits = self.actors(t["o"])
                a = self._gumbel(logits)
                reg = 1e-3 * (logits.masked_fill(~torch.isfinite(logits), 0.0) ** 2).mean()
            else:
                a, pre = self.actors(t["o"])
                reg = 1e-3 * (pre**2).mean()
            loss_a = -self.critic(t["s"], a, members=slice(0, 1)).mean() + reg
            self.opt_a.zero_grad(set_to_none=True)
            loss_a.backward()
            self.opt_a.step()
            with torch.no_grad():
                for net, tgt in ((self.actors, self.actors_t), (self.critic, self.critic_t)):
                    for p, pt in zip(net.parameters(), tgt.parameters()):
                        pt.lerp_(p, st.tau)
            out["actor_loss"] = float(loss_a.detach())
        return out


def evaluate(
    task, policy: TeamPolicy, episodes: int, seed: int, opponent: TeamPolicy | None = None
) -> np.ndarray:
    """Episode team returns of ``policy`` (with its exploration noise) for ``task``."""
    return rollout_returns(task, policy, episodes, seed, opponent=opponent)


class BehaviourTrainer:
    """Runs the phases for one task; see the module doc."""

    def __init__(self, task, settings: TrainSettings, progress: bool = True, log=print):
        self.task, self.st, self.progress, self.log = task, settings, progress, log
        torch.set_num_threads(settings.threads)
        self.gen = torch.Generator().manual_seed(settings.seed)
        self.rng = np.random.default_rng(settings.seed)
        self.env = task.make_env()
        self.env.reset(seed=settings.seed)
        state_dim = task.spec.state_size
        self.learners = Team.from_env(self.env, task.spec.agent_ids, state_dim)
        opp = tuple(task.opponent_ids)
        self.opponents = Team.from_env(self.env, opp, state_dim) if opp else None

    def _phase(
        self,
        steps: int,
        learn_opponents: bool,
        frozen: TeamPolicy | None,
        snapshots: int,
        desc: str,
    ) -> PhaseResult:
        from tqdm.auto import tqdm

        st, task, env, rng = self.st, self.task, self.env, self.rng
        learners = TeamLearner(self.learners, st, steps, self.gen)
        opp_learner = TeamLearner(self.opponents, st, steps, self.gen) if learn_opponents else None
        interval = max(1, (steps - st.start_steps) // max(1, snapshots))
        snaps: list[Snapshot] = []
        curve: list[tuple[int, float]] = []
        tenv = TaskEnv(task, env=env)  # the fixed agents' actions are given each step
        tenv.reset(seed=int(rng.integers(2**31)))
        t0 = time.perf_counter()
        ep_ret, recent = 0.0, []
        bar = tqdm(total=steps, desc=desc, unit="step", disable=not self.progress, mininterval=2.0)
        for t in range(steps):
            if t >= st.start_steps and (t - st.start_steps) % interval == 0 and snapshots:
                pol = learners.policy()
                r = evaluate(
                    task, pol, st.eval_episodes, seed=int(rng.integers(2**31)), opponent=frozen
                )
                snaps.append(Snapshot(t, float(r.mean()), pol))
                curve.append((t, float(r.mean())))
                bar.set_postfix(eval=f"{r.mean():.1f}", train=f"{np.mean(recent[-20:] or [0]):.1f}")
            s, o = tenv.state(), tenv.observe()
            a = self.learners.random_action(rng) if t < st.start_steps else learners.act(o, rng)
            ao = oo = None
            if self.opponents is not None:
                oo = tenv.observe_opponents()
                if opp_learner is not None:
                    ao = (
                        self.opponents.random_action(rng)
                        if t < st.start_steps
                        else opp_learner.act(oo, rng)
                    )
                else:
                    ao = frozen.mean_action(oo)
            step = tenv.step(a, ao)
            s2 = tenv.state()
            r_team = float(step.team_reward)
            done = float(step.terminated)
            learners.add(s, o, a, r_team, s2, tenv.observe(), done)
            if opp_learner is not None:
                r_o = float(sum(step.rewards[x] for x in self.opponents.agent_ids))
                opp_learner.add(s, oo, ao, r_o, s2, tenv.observe_opponents(), done)
            ep_ret += r_team
            if step.done:
                recent.append(ep_ret)
                ep_ret = 0.0
                tenv.reset()
            if t >= st.start_steps and t % st.update_every == 0:
                for _ in range(st.updates_per_round):
                    learners.update()
                    if opp_learner is not None:
                        opp_learner.update()
            bar.update(1)
        bar.close()
        if snapshots:
            pol = learners.policy()
            r = evaluate(
                task, pol, st.eval_episodes, seed=int(rng.integers(2**31)), opponent=frozen
            )
            snaps.append(Snapshot(steps, float(r.mean()), pol))
            curve.append((steps, float(r.mean())))
        return PhaseResult(
            snaps,
            st.start_steps,
            steps,
            curve,
            opponent=opp_learner.policy() if opp_learner else None,
            wall_s=time.perf_counter() - t0,
        )

    def run(self) -> tuple[PhaseResult, TeamPolicy | None, PhaseResult | None]:
        """(learners' phase, frozen opponents or None, opponents' phase or None)."""
        opp_phase, frozen = None, None
        if self.opponents is not None:
            if self.st.opponent_steps <= 0:
                raise ValueError(
                    f"task {self.task.spec.task_id} has fixed opponents: "
                    "opponent_steps must be positive"
                )
            opp_phase = self._phase(
                self.st.opponent_steps, True, None, 0, f"{self.task.spec.task_id} opponents"
            )
            frozen = opp_phase.opponent
            frozen.noise = 0.0
        main = self._phase(
            self.st.steps, False, frozen, self.st.snapshots, f"{self.task.spec.task_id} learners"
        )
        return main, frozen, opp_phase
