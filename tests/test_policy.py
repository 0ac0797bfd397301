"""A trained policy leaves the trainer: ``Policy.load`` and ``act`` without Ray,
``evaluate`` reproducing training's evaluation, ``--render``, ``export`` and what training
keeps, on tiny runs trained here (whose datasets are deleted before the policy is used)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).parents[1]
pytestmark = [pytest.mark.ray, pytest.mark.timeout(900)]

SMALL = [
    "--set",
    "critic_hidden=[32,32]",
    "--set",
    "ensemble_size=4",
    "--batch-size",
    "64",
    "--set",
    "compile=false",
    "--set",
    "penalty_precision=float32",
    "--updates-per-iteration",
    "10",
    "--quiet",
]


def _env():
    env = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1", "TQDM_DISABLE": "1"}
    env.pop("RAY_ADDRESS", None)
    return env


def _py(module: str, *args, timeout=600, cwd=ROOT):
    return subprocess.run(
        [sys.executable, "-m", module, *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=_env(),
    )


def _train(dataset: Path, out: Path, *extra) -> subprocess.CompletedProcess:
    r = _py("plcql_ray.train", "--dataset", dataset, "--output", out, *SMALL, *extra)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


@pytest.fixture(scope="module")
def spread_run(spread_dataset, tmp_path_factory):
    """20 updates on a copy of the spread dataset, evaluated (6 episodes, 2 workers) and
    checkpointed at 10 and 20; the copy is then deleted."""
    tmp = tmp_path_factory.mktemp("spread-run")
    data = tmp / "data"
    shutil.copytree(spread_dataset, data)
    out = tmp / "run"
    r = _train(
        data,
        out,
        "--num-updates",
        20,
        "--eval-every",
        10,
        "--checkpoint-every",
        10,
        "--eval-episodes",
        6,
        "--eval-workers",
        2,
    )
    shutil.rmtree(data)
    return out, r.stdout


@pytest.fixture(scope="module")
def cheetah_run(tmp_path_factory):
    """10 updates on 2,000 random HalfCheetah 2x3 transitions, one evaluation episode."""
    from plcql_ray.data.collect import collect

    tmp = tmp_path_factory.mktemp("cheetah-run")
    data = tmp / "data"
    collect("mamujoco/halfcheetah-2x3", "random", 2000, data, seed=0, progress=False)
    out = tmp / "run"
    _train(
        data,
        out,
        "--num-updates",
        10,
        "--eval-every",
        10,
        "--eval-episodes",
        1,
        "--eval-workers",
        1,
    )
    shutil.rmtree(data)
    return out


def _evaluations(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "evaluations.jsonl").read_text().splitlines()]


def test_training_keeps_each_evaluation_and_names_the_next_command(spread_run):
    out, stdout = spread_run
    evs = _evaluations(out)
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [e["num_updates"] for e in evs] == [10, 20]
    for e, row in zip(evs, rows):
        assert len(e["returns"]) == len(e["lengths"]) == 6 and e["workers"] == 2
        assert np.mean(e["returns"]) == pytest.approx(row["eval/return_mean"])
        assert all(n == 25 for n in e["lengths"])  # spread's episodes: 25 steps
        assert row["eval/seed"] == e["seed"]
    assert evs[0]["seed"] != evs[1]["seed"]
    for ck in (out / "checkpoints").iterdir():
        rec = json.loads((ck / "policy.json").read_text())
        assert rec["task"] == "mpe/spread" and rec["format"] == 1
        assert rec["evaluated"]["seed"] == evs[int(ck.name[-2:]) // 10 - 1]["seed"]
    assert f"next: python -m plcql_ray.evaluate {out.resolve()} --episodes 100" in stdout


# -- Policy.load and act ------------------------------------------------------------------
_NO_RAY = r"""
import json, sys
import numpy as np
from plcql_ray import Policy
from plcql_ray.envs import get_task
from plcql_ray.envs.rollout import TaskEnv

p = Policy.load(sys.argv[1])
task = get_task(p.task)
env = task.make_env()
obs, _ = env.reset(seed=3)
act = p.act(obs)  # a dict keyed by the environment's agent ids
stacked = p.act(TaskEnv(task, env=env).observe(obs))
space = {a: env.action_space(a) for a in env.agents}
print(json.dumps({
    "ids": sorted(act), "env_ids": sorted(env.agents),
    "in_space": all(space[a].contains(np.asarray(v, space[a].dtype)) for a, v in act.items()),
    "same": all(np.allclose(act[a], stacked[i, :len(act[a])]) for i, a in enumerate(p.agent_ids)),
    "ray": sorted(m for m in sys.modules if m == "ray" or m.startswith("ray.")),
    "checkpoint": p.checkpoint, "task": p.task}))
"""


def test_policy_loads_and_acts_without_ray(spread_run):
    out, _ = spread_run
    for path, ck in (
        (out, "update_00000020"),
        (out / "checkpoints" / "update_00000010", "update_00000010"),
    ):
        r = subprocess.run(
            [sys.executable, "-c", _NO_RAY, str(path)],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=ROOT,
            env=_env(),
        )
        assert r.returncode == 0, r.stderr[-3000:]
        got = json.loads(r.stdout.strip().splitlines()[-1])
        assert got["ray"] == []  # neither loading nor acting imports Ray
        assert got["ids"] == got["env_ids"] and got["in_space"] and got["same"]
        assert got["checkpoint"].endswith(ck) and got["task"] == "mpe/spread"


def test_the_readmes_policy_example_runs(spread_run):
    """The README's "Using a trained policy" Python lines as written (the path pointed at
    the run trained here, the observations an environment's)."""
    import re

    readme = (ROOT / "README.md").read_text()
    (code,) = [b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "Policy.load" in b]
    code = code.replace('"results/run1"', repr(str(spread_run[0])))
    setup = (
        "from plcql_ray.envs import get_task\n"
        "observations, _ = get_task('mpe/spread').make_env().reset(seed=0)\n"
    )
    scope: dict = {}
    exec(setup + code, scope)
    assert sorted(scope["actions"]) == ["agent_0", "agent_1", "agent_2"]
    assert all(a.shape == (5,) for a in scope["actions"].values())


def test_act_checks_its_input_and_batches(spread_run):
    from plcql_ray import Policy
    from plcql_ray.policy import PolicyInputError

    p = Policy.load(spread_run[0])
    obs = np.random.default_rng(0).normal(size=(7, 3, p.spec.obs_dim)).astype(np.float32)
    batch = p.act(obs)
    assert batch.shape == (7, 3, 5)
    assert np.allclose(batch[2], p.act(obs[2]))
    assert (batch >= 0).all() and (batch <= 1).all()  # mpe2's Box(0, 1)
    noisy = p.act(obs, deterministic=False, rng=np.random.default_rng(1))
    assert not np.allclose(noisy, batch) and (noisy >= 0).all() and (noisy <= 1).all()
    with pytest.raises(
        PolicyInputError,
        match=r"observations: shape \(3, 4\), expected "
        r"\(3, 18\)",
    ):
        p.act(np.zeros((3, 4)))
    good = {a: np.zeros(18) for a in p.agent_ids}
    with pytest.raises(PolicyInputError, match=r"missing \['agent_2'\]; unknown \['x'\]"):
        p.act({**{k: v for k, v in good.items() if k != "agent_2"}, "x": np.zeros(18)})
    with pytest.raises(PolicyInputError, match=r"observations\['agent_0'\]: shape \(17,\)"):
        p.act({**good, "agent_0": np.zeros(17)})


def test_rllib_module_from_checkpoint_gives_the_same_actions(spread_run):
    import torch
    from ray.rllib.core.rl_module.rl_module import RLModule

    from plcql_ray import Policy

    p = Policy.load(spread_run[0])
    module = RLModule.from_checkpoint(Path(p.checkpoint) / p.module_path)
    obs = np.random.default_rng(2).normal(size=(50, 3, p.spec.obs_dim)).astype(np.float32)
    with torch.no_grad():
        rl = module.forward_inference({"obs": torch.as_tensor(obs)})["actions"].numpy()
    assert np.allclose(rl, p.act(obs), atol=1e-6)


def test_a_discrete_policy_takes_legal_masks():
    """The legal-action masks reach the actors (a policy built from its record)."""
    import torch

    from plcql_ray.core.config import CoreConfig
    from plcql_ray.core.networks import DiscreteActors
    from plcql_ray.core.spec import AgentSpec
    from plcql_ray.policy import Policy, PolicyInputError

    spec = AgentSpec.discrete_agents(2, 8, 4, 3)
    torch.manual_seed(0)
    state = DiscreteActors(spec).state_dict()
    rec = {"agents": {"action_kind": "discrete"}}
    p = Policy("t", "q", ("a", "b"), (4, 4), True, (1, 1), spec, CoreConfig(), state, rec)
    obs = {"a": np.ones(4), "b": -np.ones(4)}
    free = p.act(obs)
    only = {a: np.eye(3, dtype=bool)[(free[a] + 1) % 3] for a in "ab"}  # one legal action
    forced = p.act(obs, legal=only)
    assert forced == {a: (free[a] + 1) % 3 for a in "ab"}
    arr = p.act(np.stack([obs["a"], obs["b"]]), legal=np.stack([only["a"], only["b"]]))
    assert arr.tolist() == [forced["a"], forced["b"]]
    with pytest.raises(PolicyInputError, match=r"legal\['a'\]: shape \(2,\), expected \(3,\)"):
        p.act(obs, legal={"a": np.ones(2, bool), "b": np.ones(3, bool)})


# -- evaluate -----------------------------------------------------------------------------
def test_evaluate_reports_what_training_reported(spread_run, tmp_path):
    out, _ = spread_run
    last = _evaluations(out)[-1]
    keep = tmp_path / "eval.json"
    r = _py("plcql_ray.evaluate", out, "--episodes", 6, "--out", keep)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(keep.read_text())
    assert got["seed"] == last["seed"] and got["workers"] == 2
    assert got["returns"] == last["returns"]  # the very episodes, bit for bit
    assert got["lengths"] == last["lengths"]
    assert got["return_mean"] == last["return_mean"]
    assert got["score_mean"] == pytest.approx(last["score_mean"])
    lo, hi = got["return_ci95"]
    assert lo < got["return_mean"] < hi
    assert "the same episodes" in r.stdout and "normalised score:" in r.stdout
    # another seed: other episodes, the same agents
    other = _py("plcql_ray.evaluate", out, "--episodes", 4, "--seed", 7, "--workers", 1, "--json")
    assert other.returncode == 0, other.stderr[-3000:]
    o = json.loads(other.stdout)
    assert o["seed"] == 7 and o["episodes"] == 4 and o["returns"] != last["returns"][:4]


def _gif(path: Path) -> tuple[int, tuple[int, int]]:
    from PIL import Image

    with Image.open(path) as im:
        return im.n_frames, im.size


def test_evaluate_renders_an_mpe_episode(spread_run, tmp_path):
    gif = tmp_path / "spread.gif"
    r = _py("plcql_ray.evaluate", spread_run[0], "--episodes", 2, "--workers", 1, "--render", gif)
    assert r.returncode == 0, r.stderr[-3000:]
    assert _gif(gif) == (26, (700, 700))  # 25 steps + the first frame, mpe2's size
    assert "recording:" in r.stdout and not list(tmp_path.glob(".*tmp*"))


def test_evaluate_renders_a_mamujoco_episode_headless(cheetah_run, tmp_path):
    import ctypes.util

    if ctypes.util.find_library("EGL") is None:
        pytest.skip("no EGL library for headless MuJoCo frames: make render-deps")
    gif = tmp_path / "cheetah.gif"
    r = _py(
        "plcql_ray.evaluate", cheetah_run, "--episodes", 1, "--render", gif, "--render-steps", 30
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert _gif(gif) == (31, (480, 480))  # MuJoCo's offscreen frames, through EGL


def test_mp4_recording(spread_run, tmp_path):
    mp4 = tmp_path / "spread.mp4"
    r = _py("plcql_ray.evaluate", spread_run[0], "--episodes", 1, "--render", mp4)
    assert r.returncode == 0, r.stderr[-3000:]
    import imageio.v3 as iio

    frames = iio.imread(mp4)
    assert frames.shape == (26, 700, 700, 3)


def test_data_render_replays_a_dataset_episode(spread_dataset, tmp_path):
    gif = tmp_path / "ep.gif"
    r = _py("plcql_ray.data", "render", spread_dataset, "--episode", 3, "--out", gif)
    assert r.returncode == 0, r.stderr[-3000:]
    assert _gif(gif) == (26, (700, 700))
    bad = _py("plcql_ray.data", "render", spread_dataset, "--episode", 80, "--out", gif)
    assert bad.returncode == 2
    assert bad.stderr.strip() == "error: --episode 80: the dataset has episodes 0..79"


@pytest.mark.parametrize("case", ["no-checkpoint", "format", "render-format", "damaged"])
def test_bad_input_is_one_line(case, spread_run, tmp_path):
    out, _ = spread_run
    if case == "no-checkpoint":
        args, want = [tmp_path], f"error: {tmp_path}: no checkpoint (expected a run directory"
    elif case == "format":
        ck = tmp_path / "ck"
        shutil.copytree(out / "checkpoints" / "update_00000020", ck)
        rec = json.loads((ck / "policy.json").read_text())
        (ck / "policy.json").write_text(json.dumps({**rec, "format": 99}))
        from plcql_ray.runstate import write_marker

        write_marker(ck, 20)
        args, want = [ck], "policy format 99; this version reads format 1"
    elif case == "render-format":
        args, want = [out, "--render", tmp_path / "x.avi"], "unknown format '.avi'"
    else:
        ck = tmp_path / "ck"
        shutil.copytree(out / "checkpoints" / "update_00000020", ck)
        (ck / "policy.json").write_text("{}")
        args, want = [ck], "checkpoint not intact (policy.json: checksum mismatch"
    r = _py("plcql_ray.evaluate", *args, "--episodes", 1)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and want in lines[0], r.stderr


# -- export -------------------------------------------------------------------------------
_NO_PLCQL = r"""
import json, sys
sys.modules["plcql_ray"] = None  # this process cannot import the package
import numpy as np
fmt, path, obs_file = sys.argv[1:]
obs = np.load(obs_file)
if fmt == "onnx":
    import onnxruntime as ort
    s = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    out = s.run(None, {"obs": obs})[0]
else:
    import torch
    with torch.no_grad():
        out = torch.jit.load(path)(torch.as_tensor(obs)).numpy()
np.save(obs_file + ".out.npy", out)
"""


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_export_gives_the_policys_actions_without_plcql_ray(
    fmt, spread_run, spread_dataset, tmp_path
):
    from plcql_ray import Policy
    from plcql_ray.data.reader import load_arrays

    out, _ = spread_run
    dest = tmp_path / "exported"
    r = _py("plcql_ray.export", out, "--format", fmt, "--out", dest)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "(ok)" in r.stdout
    spaces = json.loads((dest / "spaces.json").read_text())
    assert spaces["agents"] == ["agent_0", "agent_1", "agent_2"]
    assert spaces["action_low"] == [[0.0] * 5] * 3 and spaces["inputs"][0]["name"] == "obs"
    obs = load_arrays(spread_dataset, ["obs"])["obs"][:1000].astype(np.float32)
    np.save(tmp_path / "obs.npy", obs)
    p = subprocess.run(
        [
            sys.executable,
            "-c",
            _NO_PLCQL,
            fmt,
            str(dest / spaces["file"]),
            str(tmp_path / "obs.npy"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    got = np.load(tmp_path / "obs.npy.out.npy")
    want = Policy.load(out).act(obs)
    assert got.shape == (1000, 3, 5)
    assert np.abs(got - want).max() <= 1e-5


def test_policy_loads_from_object_storage(spread_run, s3, tmp_path):
    import pyarrow.fs as pafs

    from plcql_ray import Policy
    from plcql_ray.storage import resolve

    out, _ = spread_run
    fs, root = resolve("s3://plcql/runs/spread")
    pafs.copy_files(
        str(out), root, source_filesystem=pafs.LocalFileSystem(), destination_filesystem=fs
    )
    here = Policy.load(out)
    there = Policy.load("s3://plcql/runs/spread")
    assert there.checkpoint == "s3://plcql/runs/spread/checkpoints/update_00000020"
    one = Policy.load("s3://plcql/runs/spread/checkpoints/update_00000010")
    assert one.checkpoint == "s3://plcql/runs/spread/checkpoints/update_00000010"
    obs = np.random.default_rng(3).normal(size=(20, 3, here.spec.obs_dim)).astype(np.float32)
    assert np.array_equal(there.act(obs), here.act(obs))
    assert not np.array_equal(one.act(obs), here.act(obs))
    r = _py("plcql_ray.evaluate", "s3://plcql/runs/nothing", "--episodes", 1)
    assert r.returncode == 2 and "s3://plcql/runs/nothing: no checkpoint" in r.stderr
