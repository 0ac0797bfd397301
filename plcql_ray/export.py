"""``python -m plcql_ray.export PATH --format torchscript|onnx --out DIR``: the actors as
one self-contained module for all agents.

The module takes the agents' observations ``obs`` (batch, n, O) float32, each agent's
row zero-padded to the widest observation (the dataset's layout), and, on discrete
tasks, ``legal`` (batch, n, K) bool; it returns ``actions``: (batch, n, A) float32 in
each agent's own bounds (continuous, padded dimensions 0) or (batch, n) int64 (discrete,
the best legal action). The input normalisation is inside. ``spaces.json`` beside it
gives the agents, their observation and action sizes and bounds, and the tensors' names
and shapes. Loading needs only torch (TorchScript) or onnxruntime (ONNX), not
plcql_ray; ``--check`` (default on) compares the file's actions with
``Policy.act``'s on observations drawn around the input statistics.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

FORMATS = {"torchscript": "actors.pt", "onnx": "actors.onnx"}
TOLERANCE = 1e-5


class ExportedActors(nn.Module):
    """Observations -> actions, deterministic, for every agent at once."""

    def __init__(self, actors: nn.Module, discrete: bool):
        super().__init__()
        self.actors = actors.eval()
        self.discrete = discrete

    def forward(self, obs: torch.Tensor, legal: torch.Tensor | None = None) -> torch.Tensor:
        if self.discrete:
            return self.actors(obs, legal).argmax(-1)
        return self.actors(obs)[0]


def spaces(policy) -> dict[str, Any]:
    rec = policy.record["agents"]
    n, O = policy.n_agents, policy.spec.obs_dim
    inputs = [
        {
            "name": "obs",
            "shape": ["batch", n, O],
            "dtype": "float32",
            "layout": "agent i's observation in obs[:, i, :obs_sizes[i]], zeros after",
        }
    ]
    if policy.discrete:
        K = policy.spec.n_actions_max
        inputs.append(
            {
                "name": "legal",
                "shape": ["batch", n, K],
                "dtype": "bool",
                "layout": "legal[:, i, j]: agent i may take action j (j < num_actions[i])",
            }
        )
        output = {"name": "actions", "shape": ["batch", n], "dtype": "int64"}
    else:
        output = {
            "name": "actions",
            "shape": ["batch", n, policy.spec.act_dim],
            "dtype": "float32",
            "layout": "agent i's action in actions[:, i, :action_sizes[i]], within its bounds",
        }
    return {
        "task": policy.task,
        "quality": policy.quality,
        "agents": list(policy.agent_ids),
        "obs_sizes": list(policy.obs_sizes),
        "action_kind": rec["action_kind"],
        "action_sizes": list(policy.action_sizes),
        "action_low": rec["action_low"],
        "action_high": rec["action_high"],
        "num_actions": rec["num_actions"],
        "inputs": inputs,
        "output": output,
        "normalisation": "the dataset's input statistics, inside the module",
        "checkpoint": policy.checkpoint,
    }


def example_inputs(policy, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Observations around the actors' input statistics (and random legal masks)."""
    rng = np.random.default_rng(seed)
    norm = policy.actors.net.obs_norm
    mean, inv = norm.mean.numpy(), norm.inv_std.numpy()
    obs = (mean + rng.normal(size=(batch, *mean.shape)) / inv).astype(np.float32)
    for i, size in enumerate(policy.obs_sizes):
        obs[:, i, size:] = 0.0
    out = {"obs": obs}
    if policy.discrete:
        K = policy.spec.n_actions_max
        legal = rng.random((batch, policy.n_agents, K)) < 0.7
        for i, k in enumerate(policy.spec.num_actions):
            legal[:, i, k:] = False
            legal[:, i, 0] = True
        out["legal"] = legal
    return out


def export(policy, fmt: str, out: Path) -> Path:
    """Write the module and spaces.json into ``out`` (atomically: a temporary directory
    renamed into place). Returns the module's path."""
    if fmt not in FORMATS:
        raise ValueError(f"--format {fmt}: expected one of {', '.join(FORMATS)}")
    module = ExportedActors(policy.actors, policy.discrete)
    ex = example_inputs(policy, 2)
    args = tuple(torch.as_tensor(ex[k]) for k in ("obs", "legal") if k in ex)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        path = tmp / FORMATS[fmt]
        if fmt == "torchscript":
            with torch.no_grad():
                traced = torch.jit.trace(module, args, check_trace=False)
            traced.save(str(path))
        else:
            names = ["obs", "legal"][: len(args)]
            torch.onnx.export(
                module,
                args,
                str(path),
                input_names=names,
                output_names=["actions"],
                dynamo=False,
                dynamic_axes={**{k: {0: "batch"} for k in names}, "actions": {0: "batch"}},
            )
        (tmp / "spaces.json").write_text(
            json.dumps({**spaces(policy), "format": fmt, "file": path.name}, indent=1) + "\n"
        )
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out / FORMATS[fmt]


def run_exported(path: Path, inputs: dict[str, np.ndarray]) -> np.ndarray:
    """The exported file's actions (torch or onnxruntime only)."""
    if path.suffix == ".onnx":
        import onnxruntime as ort

        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        names = [i.name for i in sess.get_inputs()]
        return sess.run(None, {k: inputs[k] for k in names})[0]
    m = torch.jit.load(str(path))
    with torch.no_grad():
        return m(*(torch.as_tensor(inputs[k]) for k in ("obs", "legal") if k in inputs)).numpy()


def check(policy, path: Path, batch: int = 1000) -> float:
    """Largest difference between the file's actions and ``Policy.act``'s."""
    ex = example_inputs(policy, batch, seed=1)
    want = policy.act(ex["obs"], legal=ex.get("legal"))
    got = run_exported(path, ex)
    if policy.discrete:
        return float((got != want).mean())
    return float(np.abs(got - want).max())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m plcql_ray.export",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("path", help="run directory, checkpoint directory, or a URI of either")
    p.add_argument("--format", choices=sorted(FORMATS), default="torchscript")
    p.add_argument(
        "--out",
        help="output directory (default <run or checkpoint>/export-FORMAT;"
        " for a URI, ./export-FORMAT)",
    )
    p.add_argument(
        "--no-check",
        dest="check",
        action="store_false",
        help="skip comparing the file's actions with Policy.act's",
    )
    p.add_argument("--debug", action="store_true", help="tracebacks instead of one-line errors")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get("PLCQL_RAY_DEBUG", "") not in ("", "0")
    from plcql_ray.core.config import ConfigError
    from plcql_ray.policy import Policy

    try:
        if args.format == "onnx":
            import importlib.util

            missing = [m for m in ("onnx", "onnxruntime") if importlib.util.find_spec(m) is None]
            if missing:
                raise ConfigError(
                    f"--format onnx: needs {' and '.join(missing)} (pip install "
                    "'plcql_ray[export]')"
                )
        policy = Policy.load(args.path)
        if args.out:
            out = Path(args.out)
        elif "://" in str(args.path):
            out = Path(f"export-{args.format}")
        else:
            out = Path(args.path) / f"export-{args.format}"
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out}: is a file, expected a directory")
    except ConfigError as e:
        if debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    path = export(policy, args.format, out)
    print(
        f"exported {policy.task} actors ({policy.n_agents} agents) from "
        f"{policy.checkpoint}: {path} and {out / 'spaces.json'}"
    )
    if args.check:
        diff = check(policy, path)
        what = "fraction of actions that differ" if policy.discrete else "largest difference"
        ok = diff <= (0.0 if policy.discrete else TOLERANCE)
        print(
            f"check against Policy.act on 1000 observations: {what} {diff:.2e} "
            + ("(ok)" if ok else f"(more than {TOLERANCE:g})")
        )
        if not ok:
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
