"""Golden numbers of the update: every variant and option for a few updates, from one seed.

A refactor of ``plcql_ray.core`` must not change a number. Record the numbers before
(from a ``git worktree`` of the old commit) and after, on the same machine, and compare:

    PYTHONPATH=<old worktree> python -m tests.golden record /tmp/before.json
    python -m tests.golden record /tmp/after.json
    python -m tests.golden compare /tmp/before.json /tmp/after.json

Each case records every metric of every update (``UpdateResult.metrics``, exact float
reprs) and a SHA-256 of the final parameters, target networks, optimiser moments and RNG
state, so "identical" means bit for bit. Floating-point kernels differ between machines
(AVX2 against AVX-512), so the two records must come from one machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys

import torch

from plcql_ray.core.batch import random_batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater

CONT = AgentSpec.continuous(3, 12, 4, 2, low=-2.0, high=1.0)
DISC = AgentSpec.discrete_agents(3, 12, 4, 5)
SMALL = dict(
    critic_hidden=(16, 16), actor_hidden=(16,), par_hidden=(16,), ensemble_size=4, par_warmup=3
)
UPDATES = 12  # two actor rounds (policy_delay 5) and PPO steps after the warm-up

# (name, spec, config fields): every variant, then the options that change the update's path
CASES: list[tuple[str, AgentSpec, dict]] = [
    *[
        (f"{v}-{kind}", spec, {"variant": v, **({"k": 2} if v == "fixed-k" else {})})
        for v in ("plcql", "plcql-w1", "fixed-k", "k-n", "spacql", "cfcql", "ma-td3bc", "bc")
        for kind, spec in (("cont", CONT), ("disc", DISC))
    ],
    ("plcql-scored", CONT, {"par_agents": "scored"}),
    ("plcql-sign-aware", CONT, {"bandit_reward": "sign-aware"}),
    ("plcql-lower-confidence", CONT, {"bandit_reward": "lower-confidence"}),
    ("plcql-coverage-priced", CONT, {"bandit_reward": "coverage-priced"}),
    ("plcql-coverage-priced-disc", DISC, {"bandit_reward": "coverage-priced"}),
    ("plcql-sampled-agents", CONT, {"penalty_agents": 2, "actor_agents": 2}),
    ("plcql-sampled-agents-disc", DISC, {"penalty_agents": 2, "actor_agents": 2}),
    ("plcql-batch-norm", CONT, {"input_norm": "batch"}),
    (
        "plcql-batch-norm-sampled",
        CONT,
        {"input_norm": "batch", "penalty_agents": 2, "actor_agents": 2},
    ),
    ("plcql-expectation", CONT, {"penalty_form": "expectation"}),
    ("plcql-uniform+policy", CONT, {"cql_sampling": "uniform+policy"}),
    ("plcql-bootstrap", CONT, {"critic_bootstrap": 0.5}),
    ("plcql-every-step", CONT, {"target_update": "every-step"}),
    ("plcql-shared-actor", CONT, {"share_actor": True}),
    ("plcql-par-entropy", CONT, {"par_entropy": 0.01, "normalize_advantage": False}),
    ("plcql-chunked", CONT, {"penalty_chunk": 16}),
    ("plcql-bf16", CONT, {"penalty_precision": "bfloat16"}),
    ("ma-td3bc-no-bc", CONT, {"variant": "ma-td3bc", "actor_bc": 0.0}),
    # the baselines (core/baselines.py)
    *[
        (f"{v}-{kind}", spec, {"variant": v})
        for v, kinds in (
            ("macql", ("cont", "disc")),
            ("omar", ("cont",)),
            ("awac", ("disc",)),
            ("iql", ("cont", "disc")),
            ("ma-td3bc-cfcql", ("cont",)),
        )
        for kind, spec in (("cont", CONT), ("disc", DISC))
        if kind in kinds
    ],
]


def _digest(up: PLCQLUpdater) -> str:
    h = hashlib.sha256()

    def add(x):
        if isinstance(x, torch.Tensor):
            h.update(
                x.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
                if x.numel()
                else b""
            )
        elif isinstance(x, dict):
            for k in sorted(x, key=str):
                h.update(str(k).encode())
                add(x[k])
        elif isinstance(x, (list, tuple)):
            for v in x:
                add(v)
        else:
            h.update(repr(x).encode())

    state = up.state_dict()
    state.pop("config", None)
    state.pop("speed", None)
    add(state)
    return h.hexdigest()


def run_case(spec: AgentSpec, fields: dict, updates: int = UPDATES, seed: int = 0) -> dict:
    """One case: ``updates`` updates on fresh random batches; metrics and final digest."""
    torch.manual_seed(seed)
    cfg = CoreConfig(**{**SMALL, **fields})
    up = PLCQLUpdater(cfg, spec, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    rows = []
    for _ in range(updates):
        m = up.update(random_batch(spec, 64, seed=g)).metrics()
        rows.append(
            {
                k: (None if math.isnan(v) else float(v).hex())
                for k, v in sorted(m.items())
                if not k.startswith("perf/")
            }
        )
    return {"metrics": rows, "digest": _digest(up)}


def record(path: str) -> None:
    torch.set_num_threads(1)
    out = {name: run_case(spec, fields) for name, spec, fields in CASES}
    with open(path, "w") as fh:
        json.dump(out, fh, indent=0, sort_keys=True)
    print(f"{len(out)} cases -> {path}")


def compare(a_path: str, b_path: str) -> int:
    with open(a_path) as fa, open(b_path) as fb:
        a, b = json.load(fa), json.load(fb)
    bad = 0
    for name in sorted(set(a) | set(b)):
        if name not in a or name not in b:
            print(f"{name}: only in {'the first' if name in a else 'the second'}")
            continue  # a case added or removed is not a changed number
        ra, rb = a[name], b[name]
        diffs = [
            (i, k)
            for i, (x, y) in enumerate(zip(ra["metrics"], rb["metrics"]))
            for k in sorted(set(x) | set(y))
            if x.get(k) != y.get(k)
        ]
        same_digest = ra["digest"] == rb["digest"]
        if diffs or not same_digest:
            bad += 1
            first = diffs[0] if diffs else None
            print(
                f"{name}: DIFFERS ({len(diffs)} metric values; parameters "
                f"{'same' if same_digest else 'differ'}; first: {first})"
            )
    print(f"{len(set(a) & set(b)) - bad} of {len(set(a) & set(b))} cases bit-identical")
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.golden", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("record").add_argument("out")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    args = p.parse_args(argv)
    if args.cmd == "record":
        record(args.out)
        return 0
    return compare(args.a, args.b)


if __name__ == "__main__":
    sys.exit(main())
