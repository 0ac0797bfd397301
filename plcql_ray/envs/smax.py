"""SMAX tasks: JaxMARL's re-implementation of SMAC's unit micromanagement (optional extra).

``pip install -e '.[smax]'`` brings ``jaxmarl`` and a CPU build of ``jax``. SMAX is not
StarCraft II: its units, ranges and damage follow SMAC's unit types in JAX, the enemy is
JaxMARL's heuristic AI (``HeuristicEnemySMAX``: it shoots the closest ally), and episodes
end when one side is eliminated or at the time limit (``max_steps`` = 100 by default,
which JaxMARL counts so that an episode has at most 101 steps; SMAC's maps have their
own limits). What the pipeline sees through ``SMAXParallelEnv``:

- per-agent observations (JaxMARL's unit lists), the global state (``world_state``),
- legal-action masks from ``get_avail_actions`` (dead allies can only no-op),
- the team reward (every ally receives the same value: damage dealt, plus the win bonus),
- terminated at a win or a loss, truncated at the time limit, and the win flag of the
  last episode (``env.won``).

JAX stays inside this module: it is imported only when a SMAX environment is built, and
its CPU backend is held to one thread, so a learner's torch threads are not shared.
"""

from __future__ import annotations

import contextlib
import os
from importlib.metadata import PackageNotFoundError, version
from importlib.util import find_spec

import numpy as np

from plcql_ray.core.config import ConfigError
from plcql_ray.envs.task import Task, TaskSpec, register_task

SMAX_MAPS = ("2s3z", "3s_vs_5z", "5m_vs_6m", "6h_vs_8z")
INSTALL = "pip install -e '.[smax]'"


def smax_available() -> bool:
    return find_spec("jaxmarl") is not None and find_spec("jax") is not None


class SMAXUnavailable(ConfigError, ImportError):
    """The SMAX extra is not installed (the message says how to install it)."""


def _import_jax():
    if not smax_available():
        raise SMAXUnavailable(f"SMAX tasks need the optional extra: {INSTALL}")
    # one XLA CPU thread: the environment is small, and the learners' threads are torch's
    os.environ.setdefault(
        "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    )
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp

    if not getattr(_import_jax, "configured", False):
        # JAX warns at every os.fork() once it is loaded; the forks that follow here are
        # subprocess's fork-and-exec (Ray's daemons and workers), which run no JAX code
        import warnings

        warnings.filterwarnings(
            "ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning
        )
        # compiled steps persist across processes (each evaluation worker would otherwise
        # compile the same battle step again, 10-20 s on 2 cores)
        from plcql_ray.paths import cache_dir

        with contextlib.suppress(Exception):  # an unwritable cache only costs time
            jax.config.update("jax_compilation_cache_dir", str(cache_dir() / "jax"))
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        _import_jax.configured = True
    return jax, jnp


@contextlib.contextmanager
def _quiet_stdout():
    """Silence file descriptor 1 (JaxMARL's import prints two lines about optional
    submodules, below Python's ``sys.stdout``, so ``redirect_stdout`` cannot catch them)."""
    import sys

    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # no real stdout (captured): nothing to do
        yield
        return
    sys.stdout.flush()
    saved, null = os.dup(fd), os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, fd)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)
        os.close(null)


def _jaxmarl():
    """JaxMARL's ``make`` and ``map_name_to_scenario``, imported quietly."""
    with _quiet_stdout():
        from jaxmarl import make
        from jaxmarl.environments.smax import map_name_to_scenario
    return make, map_name_to_scenario


class SMAXParallelEnv:
    """A PettingZoo-style parallel env over JaxMARL's ``HeuristicEnemySMAX`` (no
    auto-reset: the terminal step is returned as such)."""

    def __init__(self, map_name: str, max_steps: int = 100, render_mode: str | None = None):
        jax, jnp = _import_jax()
        self.render_mode = render_mode
        make, map_name_to_scenario = _jaxmarl()

        self._jax, self._jnp = jax, jnp
        self._env = make(
            "HeuristicEnemySMAX", scenario=map_name_to_scenario(map_name), max_steps=max_steps
        )
        self.map_name = map_name
        self.possible_agents = list(self._env.agents)
        self.agents: list[str] = []
        self.num_allies = len(self.possible_agents)
        self._reset = jax.jit(self._env.reset)
        self._step = jax.jit(self._env.step_env)
        self._avail = jax.jit(self._env.get_avail_actions)
        self._key = jax.random.PRNGKey(0)
        self._state = None
        self._world_state: np.ndarray | None = None
        self.won: bool | None = None  # the last finished episode's outcome
        self.steps = 0

    # spaces, as gymnasium objects so the pipeline's slot logic reads them like mpe2's
    def observation_space(self, agent: str):
        from gymnasium import spaces

        n = int(self._env.observation_space(agent).shape[0])
        return spaces.Box(-np.inf, np.inf, (n,), np.float32)

    def action_space(self, agent: str):
        from gymnasium import spaces

        return spaces.Discrete(int(self._env.action_space(agent).n))

    @property
    def num_enemies(self) -> int:
        return int(self._env.num_enemies)

    def _obs(self, obs) -> dict[str, np.ndarray]:
        self._world_state = np.asarray(obs["world_state"], np.float32)
        return {a: np.asarray(obs[a], np.float32) for a in self.possible_agents}

    def reset(self, seed: int | None = None, options=None):
        if seed is not None:
            self._key = self._jax.random.PRNGKey(int(seed))
        self._key, k = self._jax.random.split(self._key)
        obs, self._state = self._reset(k)
        self.agents = list(self.possible_agents)
        self.steps = 0
        return self._obs(obs), {a: {} for a in self.possible_agents}

    def state(self) -> np.ndarray:
        return self._world_state

    def avail_actions(self) -> np.ndarray:
        """(n_allies, n_actions) bool: JaxMARL's available actions for the current state."""
        av = self._avail(self._state)
        return np.stack([np.asarray(av[a]) > 0 for a in self.possible_agents])

    def step(self, actions: dict[str, int]):
        jnp = self._jnp
        self._key, k = self._jax.random.split(self._key)
        acts = {a: jnp.int32(int(actions[a])) for a in self.possible_agents}
        obs, self._state, rew, dones, _ = self._step(k, self._state, acts)
        self.steps += 1
        alive = np.asarray(self._state.state.unit_alive)
        won = not alive[self.num_allies :].any()
        lost = not alive[: self.num_allies].any()
        over = bool(dones["__all__"])
        terminated = over and (won or lost)
        truncated = over and not terminated
        if over:
            self.won = bool(won and not lost)
            self.agents = []
        info = {"won": bool(won and not lost)} if over else {}
        return (
            self._obs(obs),
            {a: float(rew[a]) for a in self.possible_agents},
            {a: terminated for a in self.possible_agents},
            {a: truncated for a in self.possible_agents},
            {a: dict(info) for a in self.possible_agents},
        )

    FRAME = 480  # rendered frame size (pixels, square)

    def render(self) -> np.ndarray | None:
        """A plain drawing of the battle (``render_mode="rgb_array"``), the middle half
        of the map: allies blue, enemies red, each unit a disc sized by its type with a
        health bar; dead units grey crosses. (H, W, 3) uint8."""
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        from PIL import Image, ImageDraw

        st = self._state.state
        pos = np.asarray(st.unit_positions, float)
        alive = np.asarray(st.unit_alive, bool)
        health = np.asarray(st.unit_health, float)
        types = np.asarray(st.unit_types, int)
        max_health = np.asarray(self._env._env.unit_type_health, float)[types]
        radius = np.asarray(self._env._env.unit_type_radiuses, float)[types]
        W, H = float(self._env._env.map_width), float(self._env._env.map_height)
        size = self.FRAME
        img = Image.new("RGB", (size, size), (245, 242, 232))
        draw = ImageDraw.Draw(img)

        # the middle half of the map, where the battles are fought
        x0, y0, w, h = W / 4, H / 4, W / 2, H / 2

        def px(x, y):
            return (x - x0) / w * size, size - (y - y0) / h * size

        for i in range(len(pos)):
            x, y = px(*pos[i])
            r = max(4.0, radius[i] / w * size)
            colour = (40, 90, 200) if i < self.num_allies else (200, 50, 40)
            if not alive[i]:
                draw.line((x - r, y - r, x + r, y + r), fill=(150, 150, 150), width=2)
                draw.line((x - r, y + r, x + r, y - r), fill=(150, 150, 150), width=2)
                continue
            draw.ellipse((x - r, y - r, x + r, y + r), fill=colour)
            frac = float(np.clip(health[i] / max(max_health[i], 1e-6), 0, 1))
            draw.rectangle((x - r, y - r - 6, x + r, y - r - 3), fill=(200, 200, 200))
            draw.rectangle((x - r, y - r - 6, x - r + 2 * r * frac, y - r - 3), fill=(60, 170, 60))
        return np.asarray(img)

    def close(self) -> None:
        self._state = None


class SMAXVecEnv:
    """``num_envs`` SMAX battles stepped together: one jitted, vmapped call per step.

    One env stepped through ``SMAXParallelEnv`` spends its time in dispatch; batched, the
    battles share it (docs/performance.md has the rates). Finished battles reset inside
    the same call (the
    outcome of the one that ended is returned with the step), so ``step`` always returns
    the observations the next actions are chosen on.

    Arrays: obs (B, n, O) float32, state (B, S) float32, avail (B, n, K) bool,
    reward (B,) float32 (the team reward), terminated / truncated / won (B,) bool.
    """

    def __init__(self, map_name: str, num_envs: int, max_steps: int = 100, seed: int = 0):
        if num_envs < 1:
            raise ValueError(f"num_envs must be positive, got {num_envs}")
        jax, jnp = _import_jax()
        make, map_name_to_scenario = _jaxmarl()

        self._jax = jax
        env = make(
            "HeuristicEnemySMAX", scenario=map_name_to_scenario(map_name), max_steps=max_steps
        )
        self.map_name, self.num_envs = map_name, num_envs
        agents = list(env.agents)
        self.agent_ids = tuple(agents)
        n = self.num_allies = len(agents)

        def observe(obs, state):
            o = jnp.stack([obs[a] for a in agents]).astype(jnp.float32)
            av = env.get_avail_actions(state)
            return o, obs["world_state"].astype(jnp.float32), jnp.stack([av[a] > 0 for a in agents])

        def reset_one(key):
            obs, state = env.reset(key)
            # reset leaves one leaf weakly typed, a step does not: strong types throughout,
            # so the step compiles once, not once per kind of state
            state = jax.tree_util.tree_map(
                lambda x: jax.lax.convert_element_type(x, x.dtype), state
            )
            return (state, *observe(obs, state))

        def step_one(key, state, act):
            k_step, k_reset = jax.random.split(key)
            obs, st, rew, dones, _ = env.step_env(
                k_step, state, {a: act[i] for i, a in enumerate(agents)}
            )
            alive = st.state.unit_alive
            lost = ~alive[:n].any()
            won = ~alive[n:].any() & ~lost
            over = dones["__all__"]
            terminated = over & (won | lost)
            obs_r, st_r = env.reset(k_reset)
            st = jax.tree_util.tree_map(lambda a, b: jnp.where(over, a, b), st_r, st)
            obs = jax.tree_util.tree_map(lambda a, b: jnp.where(over, a, b), obs_r, obs)
            return (
                st,
                *observe(obs, st),
                rew[agents[0]].astype(jnp.float32),
                terminated,
                over & ~terminated,
                over & won,
            )

        self._reset = jax.jit(jax.vmap(reset_one))
        self._step = jax.jit(jax.vmap(step_one))
        self._key = jax.random.PRNGKey(seed)
        self._state = None  # ``reset`` starts the battles

    def _keys(self):
        self._key, k = self._jax.random.split(self._key)
        return self._jax.random.split(k, self.num_envs)

    def reset(self, seed: int | None = None):
        """(obs, state, avail) of ``num_envs`` fresh battles."""
        if seed is not None:
            self._key = self._jax.random.PRNGKey(int(seed))
        self._state, o, s, av = self._reset(self._keys())
        return np.array(o), np.array(s), np.array(av)  # writable copies (torch reads them)

    def step(self, actions: np.ndarray):
        """actions (B, n) int -> (obs, state, avail, reward, terminated, truncated, won);
        where a battle ended, obs/state/avail are already the next battle's first."""
        if self._state is None:
            raise RuntimeError("SMAXVecEnv.step before reset")
        a = self._jax.numpy.asarray(np.asarray(actions, np.int32))
        self._state, *out = self._step(self._keys(), self._state, a)
        return tuple(np.array(x) for x in out)


class SMAXTask(Task):
    """``smax/<map>``: all allies learn; the enemy is JaxMARL's heuristic AI."""

    # CFCQL's SMAC datasets (mixed: medium and expert in equal parts); random is also
    # collectable, but not built by default
    qualities = ("medium-replay", "medium", "expert", "mixed")

    def __init__(self, map_name: str, max_steps: int = 100):
        self.map_name, self.max_steps = map_name, max_steps
        env = self.make_env()
        obs, _ = env.reset(seed=0)
        agents = tuple(env.possible_agents)
        n_act = tuple(int(env.action_space(a).n) for a in agents)
        self.spec = TaskSpec(
            task_id=f"smax/{map_name}",
            agent_ids=agents,
            obs_sizes=tuple(int(env.observation_space(a).shape[0]) for a in agents),
            action_kind="discrete",
            action_sizes=(1,) * len(agents),
            num_actions=n_act,
            state_size=int(env.state().shape[0]),
            # JaxMARL checks the limit before counting the step: max_steps + 1 steps
            episode_length=max_steps + 1,
            reward="the allies' shared reward (damage dealt to the enemy, plus 1 for a win)",
            state="JaxMARL's world_state (every unit's features)",
            env_settings={
                "env": "jaxmarl HeuristicEnemySMAX",
                "map": map_name,
                "max_steps": max_steps,
                "enemies": env.num_enemies,
            },
            reference_returns={"random": None, "expert": None},
        )
        env.close()

    def make_env(self, seed: int | None = None, render_mode: str | None = None) -> SMAXParallelEnv:
        """``render_mode="rgb_array"``: a plain drawing of the units (``render``)."""
        return SMAXParallelEnv(self.map_name, self.max_steps, render_mode)

    def make_vec_env(self, num_envs: int, seed: int = 0) -> SMAXVecEnv:
        """``num_envs`` battles stepped together (evaluation, behaviour training)."""
        return SMAXVecEnv(self.map_name, num_envs, self.max_steps, seed)

    def state(self, env, obs) -> np.ndarray:
        return env.state()

    def legal_actions(self, env, obs) -> np.ndarray:
        return env.avail_actions()

    def team_reward(self, agent_rewards: np.ndarray) -> float:
        """Every ally receives the team's reward: one copy, not the sum of n."""
        return float(agent_rewards[0]) if len(agent_rewards) else 0.0

    def training_defaults(self) -> dict:
        return {"reward_scale": 1.0, "state_source": "env"}

    def package_versions(self) -> dict[str, str]:
        out = {}
        for p in ("jaxmarl", "jax", "jaxlib"):
            with contextlib.suppress(PackageNotFoundError):
                out[p] = version(p)
        return out


def _factory(m):
    if m["map"] not in SMAX_MAPS:
        from plcql_ray.envs.task import UnknownTaskError

        raise UnknownTaskError(f"unknown SMAX map {m['map']!r}; known: {', '.join(SMAX_MAPS)}")
    if not smax_available():
        raise SMAXUnavailable(f"task smax/{m['map']} needs the optional extra: {INSTALL}")
    return SMAXTask(m["map"])


register_task(
    r"smax/(?P<map>[A-Za-z0-9_]+)",
    "smax/2s3z",
    _factory,
    unavailable=lambda: None if smax_available() else INSTALL,
)
