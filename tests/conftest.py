"""Shared fixtures: small synthetic datasets and a 2-CPU Ray instance."""

from __future__ import annotations

import os

import numpy as np
import pytest

# One torch/OpenMP thread per test process (inherited by the CLI subprocesses and Ray's
# workers): the tests' tensors are small, and a process spinning 2 OpenMP threads while
# any other process (a Ray worker, an evaluation, a Ray Data task) wants a core is
# measured 10-60x slower on the 2-core machine (20 tiny updates: 24-25 s at 2 threads
# beside one busy process, 0.4-1.9 s at 1).
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("RAY_DATA_DISABLE_PROGRESS_BARS", "1")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("TQDM_DISABLE", "1")

from plcql_ray.data.schema import DatasetCard  # noqa: E402
from plcql_ray.data.writer import DatasetWriter  # noqa: E402


def synthetic_card(
    obs_sizes=(4, 6), action_sizes=(2, 3), discrete=False, num_actions=(3, 5), episode_length=5
) -> DatasetCard:
    n = len(obs_sizes)
    kw = {}
    if discrete:
        kw = dict(num_actions=list(num_actions), action_sizes=[1] * n)
    else:
        kw = dict(
            action_sizes=list(action_sizes),
            action_low=[[-1.0] * s for s in action_sizes],
            action_high=[[1.0] * s for s in action_sizes],
        )
    return DatasetCard(
        task="test/synthetic",
        agent_ids=[f"a{i}" for i in range(n)],
        obs_sizes=list(obs_sizes),
        action_kind="discrete" if discrete else "continuous",
        state_size=int(sum(obs_sizes)),
        episode_length=episode_length,
        quality="random",
        behaviour_policy="synthetic",
        seed=0,
        has_agent_rewards=True,
        reference_returns={"random": -1.0, "expert": 1.0},
        **kw,
    )


def synthetic_episode(card: DatasetCard, T: int, rng: np.random.Generator, truncated=True):
    """A consistent episode (next_obs = following obs) with zero padding."""
    n, O = card.n_agents, card.obs_max
    obs = np.zeros((T + 1, n, O), np.float32)
    for i, s in enumerate(card.obs_sizes):
        obs[:, i, :s] = rng.standard_normal((T + 1, s))
    state = obs.reshape(T + 1, -1)[:, : card.state_size].copy()
    if card.discrete:
        K = card.num_actions_max
        legal = np.zeros((T + 1, n, K), bool)
        actions = np.zeros((T, n), np.int64)
        for i, k in enumerate(card.num_actions):
            legal[:, i, :k] = rng.random((T + 1, k)) < 0.7
            legal[:, i, 0] = True
            for t in range(T):
                choices = np.flatnonzero(legal[t, i])
                actions[t, i] = rng.choice(choices)
    else:
        actions = np.zeros((T, n, card.act_max), np.float32)
        for i, s in enumerate(card.action_sizes):
            actions[:, i, :s] = rng.uniform(-1, 1, (T, s))
    ep = dict(
        state=state[:-1],
        obs=obs[:-1],
        actions=actions,
        reward=rng.standard_normal(T).astype(np.float32),
        agent_rewards=rng.standard_normal((T, n)).astype(np.float32),
        next_state=state[1:],
        next_obs=obs[1:],
        terminated=np.r_[np.zeros(T - 1, bool), [not truncated]],
        truncated=np.r_[np.zeros(T - 1, bool), [truncated]],
    )
    if card.discrete:
        ep["legal_actions"] = legal[:-1]
        ep["next_legal_actions"] = legal[1:]
    return ep


def write_synthetic(path, card=None, episodes=6, T=5, shard_rows=12, seed=0):
    card = card or synthetic_card(episode_length=T)
    rng = np.random.default_rng(seed)
    eps = []
    with DatasetWriter(path, card, shard_rows=shard_rows) as w:
        for e in range(episodes):
            ep = synthetic_episode(card, T, rng, truncated=e % 2 == 0)
            w.add_episode(**ep)
            eps.append(ep)
    return w.card, eps


@pytest.fixture
def synthetic_dataset(tmp_path):
    path = tmp_path / "ds"
    card, eps = write_synthetic(path)
    return path, card, eps


@pytest.fixture(scope="module")
def ray_2cpu():
    """A local Ray instance with 2 CPUs (this project's CI machine), per test module."""
    import ray

    if not ray.is_initialized():
        ray.init(
            address="local",
            num_cpus=2,
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
        )
    from ray.data import DataContext

    ctx = DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.print_on_execution_start = False
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def s3():
    """A moto S3 server on a free port; the environment every child process inherits
    (pyarrow reads AWS_ENDPOINT_URL), and one bucket, ``plcql``."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    moto_server = pytest.importorskip("moto.server", reason="moto[server] (the test extra)")
    import logging

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # a line per request otherwise
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    env = {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
        "AWS_EC2_METADATA_DISABLED": "true",
    }
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import boto3

    client = boto3.client("s3")
    client.create_bucket(Bucket="plcql")
    try:
        yield client
    finally:
        server.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def s3_keys(client, prefix: str) -> list[str]:
    """The objects under ``prefix`` (not the empty "dir/" markers pyarrow keeps)."""
    r = client.list_objects_v2(Bucket="plcql", Prefix=prefix)
    return sorted(
        o["Key"][len(prefix) :] for o in r.get("Contents", []) if not o["Key"].endswith("/")
    )


@pytest.fixture(scope="session")
def spread_dataset(tmp_path_factory):
    """2000 real mpe/spread transitions from the uniform-random policy (80 episodes)."""
    from plcql_ray.data.collect import collect

    path = tmp_path_factory.mktemp("data") / "spread-random"
    collect("mpe/spread", "random", 2000, path, seed=0, progress=False)
    return path


def kill_processes(match) -> int:
    """SIGKILL the processes ``match(proc)`` selects (psutil processes), never this one.
    Tests stop their own Ray processes this way: ``ray stop --force`` would also kill any
    other Ray instance on the machine (a user's training run, a background experiment)."""
    import psutil

    me, n = os.getpid(), 0
    for p in psutil.process_iter():
        try:
            if p.pid != me and match(p):
                p.kill()
                n += 1
        except psutil.Error:
            pass
    return n


def in_session(sid: int):
    """Selects the processes of session ``sid`` (a subprocess started with
    ``start_new_session=True`` and everything it spawned, Ray's daemons included)."""

    def match(p):
        return os.getsid(p.pid) == sid

    return match


def cmdline_contains(token: str):
    def match(p):
        return token in " ".join(p.cmdline())

    return match


def cmdline_matches(pattern: str):
    """Selects processes whose command line matches the regular expression ``pattern``."""
    import re

    rx = re.compile(pattern)

    def match(p):
        return rx.search(" ".join(p.cmdline())) is not None

    return match


# PLCQL_TEST_TIMELINE=DIR: each test's start and end (wall clock, per pytest worker) as one
# JSON line in DIR/<worker>.jsonl, to see how a parallel run spends its time
_TIMELINE = os.environ.get("PLCQL_TEST_TIMELINE")
_started: dict[str, float] = {}


def pytest_runtest_logstart(nodeid, location):
    if _TIMELINE:
        import time

        _started[nodeid] = time.time()


def pytest_runtest_logfinish(nodeid, location):
    if _TIMELINE and nodeid in _started:
        import json
        import time

        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        os.makedirs(_TIMELINE, exist_ok=True)
        with open(os.path.join(_TIMELINE, f"{worker}.jsonl"), "a") as fh:
            row = {"test": nodeid, "start": _started.pop(nodeid), "end": time.time()}
            fh.write(json.dumps(row) + "\n")
