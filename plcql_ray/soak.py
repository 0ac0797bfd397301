"""``python -m plcql_ray.soak``: training under random faults, checked for sameness.

Each round trains one short run (``plcql_ray.train`` as a user starts it, one remote
learner) while a seeded schedule kills, at random moments, either a learner process
(the run must restart it by itself from its last checkpoint) or the driver's whole
process group with SIGKILL (the soak then starts it again with ``--resume``). When the
run finishes, its metrics (every iteration exactly once, the same losses) and its final
parameters must equal those of an uninterrupted run with the same seed, bit for bit.
Rounds repeat until ``--minutes`` have passed; ``soak.json`` records every fault, how the
run came through it and the verdict. Exit status 1 if any round differs or fails.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from plcql_ray import runstate

SMALL = [
    "--set",
    "critic_hidden=[32,32]",
    "--set",
    "actor_hidden=[32]",
    "--set",
    "par_hidden=[16]",
    "--set",
    "ensemble_size=2",
    "--batch-size",
    "64",
    "--set",
    "compile=false",
    "--set",
    "penalty_precision=float32",
    "--eval-episodes",
    "2",
    "--eval-workers",
    "1",
    "--quiet",
]
COMPARED = ("losses/critic_td", "losses/penalty", "losses/actor", "q/mean", "par/expected_k")


def _env() -> dict[str, str]:
    env = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1", "TQDM_DISABLE": "1"}
    env.pop("RAY_ADDRESS", None)
    return env


def _procs():
    import psutil

    return psutil.process_iter(["pid", "cmdline"])


def _session_processes(sid: int) -> list:
    """The processes of the driver's session: its Ray daemons and workers included."""
    out = []
    for p in _procs():
        try:
            if p.pid != os.getpid() and os.getsid(p.pid) == sid:
                out.append(p)
        except (OSError, ProcessLookupError):
            pass
    return out


def _learners(sid: int) -> list[int]:
    """The driver's remote learner processes (RLlib's ``_WrappedExecutable`` actors)."""
    return [
        p.pid
        for p in _session_processes(sid)
        if "_WrappedExecutable" in " ".join(p.info["cmdline"] or [])
    ]


def _kill_session(sid: int) -> None:
    import re

    import psutil

    pat = re.compile(rf"session_[0-9_-]+_{sid}\b")  # Ray's session dir names its driver
    for p in _procs():
        try:
            if p.pid != os.getpid() and (
                os.getsid(p.pid) == sid or pat.search(" ".join(p.info["cmdline"] or []))
            ):
                p.kill()
        except (OSError, psutil.Error):
            pass


class Round:
    """One run from start to its last update, faults injected on the way."""

    def __init__(
        self, cmd: list[str], out: Path, rng: random.Random, delays: tuple[float, float], log
    ):
        self.cmd, self.out, self.rng, self.delays, self.log = cmd, out, rng, delays, log
        self.faults: list[dict[str, Any]] = []
        self.logfile: Any = None

    def _start(self, resume: bool) -> subprocess.Popen:
        args = [*self.cmd, "--output", str(self.out)] + (["--resume"] if resume else [])
        self.logfile.write(f"$ {' '.join(args[1:])}\n")
        self.logfile.flush()
        # output to a file, never a pipe: a pipe nobody reads while we wait would fill up
        # and stall the run
        return subprocess.Popen(
            args, env=_env(), stdout=self.logfile, stderr=subprocess.STDOUT, start_new_session=True
        )

    def _done_updates(self) -> int:
        rows = runstate.read_metrics(self.out / "metrics.jsonl")
        return int(rows[-1]["num_updates"]) if rows else 0

    def tail(self) -> str:
        self.logfile.flush()
        return Path(self.logfile.name).read_text()[-1500:]

    def run(self, max_restarts: int = 50) -> int:
        """Returns the run's final exit status (0: it finished)."""
        self.logfile = open(self.out.parent / f"{self.out.name}.log", "w")  # noqa: SIM115
        try:
            return self._run(max_restarts)
        finally:
            self.logfile.close()

    def _run(self, max_restarts: int) -> int:
        # the first fault comes after the first iteration: faults at start-up (before Ray
        # is up) would mostly test Ray's start, and could never hit a learner
        p, restarts, last_fault_at = self._start(False), 0, 0
        while True:
            # the fault clock starts once the run has got past the last fault's update
            # (after a restart it first redoes what was lost), so every fault finds it
            # making progress and the round ends
            while p.poll() is None and self._done_updates() <= last_fault_at:
                time.sleep(0.5)
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=self.rng.uniform(*self.delays))
            if p.returncode is not None:
                if p.returncode == 0 or restarts >= max_restarts:
                    return p.returncode
                # a run that died of its own accord (not a fault we injected): resumed
                # too, and recorded: the verdict counts it as a failure
                self.faults.append(
                    {"kind": "unplanned exit", "rc": p.returncode, "tail": self.tail()}
                )
                p, restarts = self._start(True), restarts + 1
                continue
            kind = self.rng.choice(("learner", "driver"))
            last_fault_at = self._done_updates()
            if kind == "learner":
                pids = _learners(p.pid)
                if not pids:  # rebuilding its learners right now: a driver fault instead
                    kind = "driver"
                else:
                    for pid in pids:
                        os.kill(pid, signal.SIGKILL)
                    self.faults.append({"kind": "learner", "after_updates": last_fault_at})
                    self.log(f"  killed learner(s) {pids} after update {last_fault_at}")
                    continue
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            _kill_session(p.pid)
            self.faults.append({"kind": "driver", "after_updates": last_fault_at})
            self.log(f"  killed the driver after update {last_fault_at}; resuming")
            p, restarts = self._start(True), restarts + 1


def compare(out: Path, ref: Path, total: int, per_iter: int) -> list[str]:
    """What differs from the reference run (empty: the same run)."""
    bad = []
    rows = runstate.read_metrics(out / "metrics.jsonl")
    ref_rows = runstate.read_metrics(ref / "metrics.jsonl")
    want = list(range(per_iter, total + 1, per_iter))
    got = [r["num_updates"] for r in rows]
    if got != want:
        bad.append(f"iterations {got} (expected each of {want[0]}..{want[-1]} once)")
    for a, b in zip(rows, ref_rows):
        for k in COMPARED:
            if a.get(k) != b.get(k):
                bad.append(f"update {a['num_updates']}: {k} {a.get(k)} != {b.get(k)}")
                break
    last = sorted((out / "checkpoints").glob("update_*"))
    if not last:
        return [*bad, "no final checkpoint"]
    p, q = (
        runstate.module_state(last[-1]),
        runstate.module_state(sorted((ref / "checkpoints").glob("update_*"))[-1]),
    )
    diff = [k for k in q if k not in p or not np.array_equal(np.asarray(p[k]), np.asarray(q[k]))]
    if diff:
        bad.append(f"final parameters differ in {len(diff)} tensors, e.g. {diff[0]}")
    return bad


def soak(
    minutes: float,
    seed: int,
    output: Path,
    num_updates: int,
    per_iter: int,
    checkpoint_every: int,
    delays: tuple[float, float],
    log=print,
) -> dict[str, Any]:
    from plcql_ray.data.collect import collect

    output.mkdir(parents=True, exist_ok=True)
    data = output / "spread-random"
    if not (data / "card.json").exists():
        collect("mpe/spread", "random", 3000, data, seed=0, progress=False)
    cmd = [
        sys.executable,
        "-m",
        "plcql_ray.train",
        "--dataset",
        str(data),
        "--num-updates",
        str(num_updates),
        "--updates-per-iteration",
        str(per_iter),
        "--checkpoint-every",
        str(checkpoint_every),
        "--eval-every",
        str(num_updates),
        "--num-learners",
        "1",
        "--max-failures",
        "1000",
        "--seed",
        str(seed),
        *SMALL,
    ]
    ref = output / "reference"
    if not (ref / "result.json").exists():
        log("reference run (uninterrupted)")
        r = subprocess.run([*cmd, "--output", str(ref)], env=_env(), capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"the reference run failed:\n{r.stderr[-3000:]}")
    rng = random.Random(seed)
    t0, rounds = time.time(), []
    while time.time() - t0 < minutes * 60:
        i = len(rounds)
        out = output / f"round-{i:03d}"
        if out.exists():
            import shutil

            shutil.rmtree(out)
        log(f"round {i}")
        rd = Round(cmd, out, rng, delays, log)
        t1 = time.time()
        rc = rd.run()
        diff = compare(out, ref, num_updates, per_iter) if rc == 0 else [f"exit {rc}: {rd.tail()}"]
        unplanned = [f for f in rd.faults if f["kind"] == "unplanned exit"]
        ok = not diff and not unplanned
        rounds.append(
            {
                "round": i,
                "ok": ok,
                "wall_s": round(time.time() - t1, 1),
                "faults": rd.faults,
                "differences": diff,
            }
        )
        log(
            f"  round {i}: {len(rd.faults)} faults, "
            + ("identical to the reference" if ok else f"DIFFERS: {diff or unplanned}")
        )
        report = summary(rounds, minutes, seed, time.time() - t0)
        (output / "soak.json").write_text(json.dumps(report, indent=1) + "\n")
    return summary(rounds, minutes, seed, time.time() - t0)


def summary(rounds: list[dict], minutes: float, seed: int, wall: float) -> dict[str, Any]:
    faults = [f for r in rounds for f in r["faults"]]
    return {
        "minutes_asked": minutes,
        "wall_s": round(wall, 1),
        "seed": seed,
        "rounds": len(rounds),
        "rounds_identical": sum(r["ok"] for r in rounds),
        "faults": len(faults),
        "learner_kills": sum(f["kind"] == "learner" for f in faults),
        "driver_kills": sum(f["kind"] == "driver" for f in faults),
        "unplanned_exits": sum(f["kind"] == "unplanned exit" for f in faults),
        "ok": bool(rounds) and all(r["ok"] for r in rounds),
        "per_round": rounds,
    }


def build_parser():
    import argparse

    k = argparse.ArgumentParser(
        prog="python -m plcql_ray.soak",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    k.add_argument("--minutes", type=float, default=30.0, help="keep starting rounds until")
    k.add_argument("--seed", type=int, default=0, help="seeds the fault schedule and runs")
    k.add_argument("--output", help="working directory (default: <results>/soak)")
    k.add_argument("--num-updates", type=int, default=3000, help="updates per round")
    k.add_argument("--updates-per-iteration", type=int, default=10)
    k.add_argument("--checkpoint-every", type=int, default=100)
    k.add_argument(
        "--delay",
        type=float,
        nargs=2,
        default=(10.0, 40.0),
        metavar=("MIN", "MAX"),
        help="seconds between faults, uniform",
    )
    return k


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from plcql_ray.paths import results_location

    if (
        args.num_updates % args.updates_per_iteration
        or args.checkpoint_every % args.updates_per_iteration
    ):
        print(
            "error: --num-updates and --checkpoint-every must be multiples of "
            "--updates-per-iteration",
            file=sys.stderr,
        )
        return 2
    target = args.output or results_location("soak")
    if "://" in target:  # its rounds kill and restart local runs; results stay here
        print(f"error: --output {target}: the soak writes to a local directory", file=sys.stderr)
        return 2
    out = Path(target)
    rep = soak(
        args.minutes,
        args.seed,
        out,
        args.num_updates,
        args.updates_per_iteration,
        args.checkpoint_every,
        tuple(args.delay),
        log=lambda m: print(m, flush=True),
    )
    print(
        f"soak: {rep['rounds']} rounds in {rep['wall_s'] / 60:.1f} min, {rep['faults']} "
        f"faults ({rep['learner_kills']} learner kills, {rep['driver_kills']} driver "
        f"kills); {rep['rounds_identical']} of {rep['rounds']} rounds identical to the "
        f"uninterrupted run ({out / 'soak.json'})"
    )
    return 0 if rep["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
