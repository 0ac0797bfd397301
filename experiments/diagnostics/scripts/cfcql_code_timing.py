"""Time CFCQL's published continuous learner (thu-rllab/CFCQL, ``MATD3CC``) beside our
``cfcql`` variant, in interleaved pairs on this machine (docs/performance.md).

Their class is imported from a checkout given on the command line and run unchanged on
random data at MPE spread's shapes (3 agents, observations of 18, ``--act`` action
entries, batch 1,024, hidden 64, 10 sampled actions) with the flags of `main.py --cql
--cf_cql --central_critic` (alpha 1.0, lr 0.01). Get their code with the search tool's
fetch (github:thu-rllab/CFCQL), then `git --git-dir=<mirror> archive HEAD continuous |
tar -x -C "$SCRATCH"`. It is only imported to be timed, never copied into the project.

    python experiments/diagnostics/scripts/cfcql_code_timing.py CFCQL_CONTINUOUS_DIR \\
        [--pairs 4] [--act 2] [--threads 2] [--rounds 12] [--precision float32] \\
        [--set FIELD=VALUE ...]

One pair is one fresh process timing CFCQL's round (1 full update + 4 critic-only
updates + the target update, CFCQL's schedule; reported per update) and one fresh process
of `python -m plcql_ray.bench core --variant cfcql --act A --precision float32 --compile
true --threads T` (``--precision bfloat16``: our bf16 penalty instead). Prints each
pair's times and ratio, then the median ratio. Absolute times differ 2x between
machines of one kind and with the host's load: quote ratios of one sitting.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]


def time_cfcql_code(src: str, act: int, threads: int, rounds: int, batch: int = 1024) -> float:
    """ms per critic update inside CFCQL's 5-update round, in this process."""
    import time

    import torch
    from cfcql_code import build_matd3cc  # this directory's helper

    torch.set_num_threads(threads)
    n, obs = 3, 18
    learner = build_matd3cc(src, n, obs, act, batch=batch)
    g = torch.Generator().manual_seed(0)

    def batch_():
        return (
            [torch.randn(batch, obs, generator=g) for _ in range(n)],
            [torch.rand(batch, act, generator=g) * 2 - 1 for _ in range(n)],
            [torch.randn(batch, generator=g) for _ in range(n)],
            [torch.randn(batch, obs, generator=g) for _ in range(n)],
            [torch.zeros(batch) for _ in range(n)],
            [torch.rand(batch, act, generator=g) * 2 - 1 for _ in range(n)],
        )

    data = [batch_() for _ in range(8)]
    step = [0]

    def one_round():
        learner.update(data[step[0] % 8], 0)
        step[0] += 1
        for j in range(4):
            learner.update(data[step[0] % 8], j + 1, only_critic=True)
            step[0] += 1
        learner.update_all_targets()

    one_round()  # warm-up
    times = []
    for _ in range(max(2, rounds // 4)):
        t0 = time.perf_counter()
        one_round()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times) / 5


def time_ours(act: int, threads: int, precision: str = "float32", sets=()) -> float:
    """ms per update of `bench core --variant cfcql` (with ``--set`` fields), in a fresh
    process."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        subprocess.run(
            [
                sys.executable,
                "-m",
                "plcql_ray.bench",
                "core",
                "--variant",
                "cfcql",
                "--act",
                str(act),
                "--precision",
                precision,
                "--compile",
                "true",
                "--threads",
                str(threads),
                "--iters",
                "20",
                "--json",
                str(out),
                *(x for f in sets for x in ("--set", f)),
            ],
            cwd=ROOT,
            check=True,
            capture_output=True,
            text=True,
        )
        return float(json.loads(out.read_text())["runs"][0]["ms_per_update"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("src", help="CFCQL's continuous/ directory")
    p.add_argument("--pairs", type=int, default=4)
    p.add_argument("--act", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=12)
    p.add_argument(
        "--precision",
        choices=["float32", "bfloat16"],
        default="float32",
        help="our penalty's precision (float32: the same math as theirs; "
        "bfloat16: our penalty_precision option, 0.2-0.6%% gradient error)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a field for our side, as bench core's --set (e.g. penalty_chunk=256)",
    )
    p.add_argument("--only-theirs", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.only_theirs:  # the child process of one pair
        print(f"theirs_ms={time_cfcql_code(a.src, a.act, a.threads, a.rounds):.3f}")
        return
    ratios = []
    for i in range(a.pairs):
        r = subprocess.run(
            [
                sys.executable,
                __file__,
                a.src,
                "--act",
                str(a.act),
                "--threads",
                str(a.threads),
                "--rounds",
                str(a.rounds),
                "--only-theirs",
            ],
            check=True,
            capture_output=True,
            text=True,
            env={**os.environ, "PYTHONWARNINGS": "ignore"},
        )
        theirs = float(re.search(r"theirs_ms=([0-9.]+)", r.stdout).group(1))
        ours = time_ours(a.act, a.threads, a.precision, a.set)
        ratios.append(theirs / ours)
        print(
            f"pair {i + 1}: CFCQL's code {theirs:.1f} ms/update, ours {ours:.2f} ms/update: "
            f"{ratios[-1]:.2f}x",
            flush=True,
        )
    print(
        f"median {statistics.median(ratios):.2f}x over {a.pairs} pairs "
        f"(min {min(ratios):.2f}x, max {max(ratios):.2f}x)"
    )


if __name__ == "__main__":
    main()
