"""``python -m plcql_ray.bench``: performance figures (not timed tests).

``core``: one full update of the chosen variant on random tensors at the given shapes,
median over iterations after warm-up, with the PAR-target phase timed on its own and
the target-ensemble evaluations per transition. ``--impl both`` also times Algorithm 1's
plain path (``core.algorithm``: every counterfactual joint action materialised, autograd
PPO) in the same run and reports the ratio. ``scaling``: the update against the number
of agents (``goals`` reprints a saved run's goal ratios). ``par``: the PAR policy's PPO
step against its own matmuls replayed alone, beside the machine's measured peak.
``soak``: training under random learner and driver kills, each run checked against an
uninterrupted one (``plcql_ray/soak.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from functools import partial

import torch

from plcql_ray.core.batch import random_batch  # noqa: F401 (re-exported for callers)
from plcql_ray.core.config import VARIANTS, ConfigError, CoreConfig, check_fields
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater


def _compile_arg(v: str) -> bool | str:
    v = v.lower()
    if v in ("auto",):
        return "auto"
    if v in ("1", "true", "on", "yes"):
        return True
    if v in ("0", "false", "off", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected auto, true or false, got {v!r}")


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def count_flops(fn) -> int:
    """Floating-point operations of one call of ``fn`` as torch's ``FlopCounterMode``
    counts them: the matmuls (mm, bmm, addmm, baddbmm, ...) forward and backward, 2 per
    multiply-add; elementwise work is not counted. Run on an eager updater (the counts do
    not depend on compilation or precision)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def matmul_peak_gflops(device: str = "cpu", size: int = 2048, reps: int = 5) -> float:
    """The machine's own limit, measured now on the current threads: GFLOP/s of a large
    fp32 matmul (size x size by size x size, the best of ``reps``)."""
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    a @ b  # warm-up
    best = float("inf")
    for _ in range(reps):
        _sync(device)
        t0 = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * size**3 / best / 1e9


def _rate(gflop: float, ms: float, peak: float) -> str:
    """'x GFLOP, y GFLOP/s (z% of peak)' for one phase."""
    rate = gflop / (ms / 1e3) if ms > 0 else float("nan")
    return f"{gflop:.2f} GFLOP, {rate:.1f} GFLOP/s ({100 * rate / peak:.0f}% of peak)"


def update_flops(
    cfg: CoreConfig, spec: AgentSpec, batch: int, device: str = "cpu"
) -> dict[str, int]:
    """FLOPs of one update and of its phases at these shapes (an eager float32 twin; an
    update's figure is a whole ``update_cycle``'s over its length, so the actor step
    counts once per ``policy_delay`` updates and the PAR step once per ``par_every``)."""
    from plcql_ray.core.batch import encode_actions
    from plcql_ray.core.speed.ppo import par_ppo_update

    twin = steady(dataclasses.replace(cfg, compile=False, penalty_precision="float32"))
    up = PLCQLUpdater(twin, spec, device=device, seed=0)
    up.prepare(batch)
    b = random_batch(spec, batch, device)
    a_enc = encode_actions(b.actions, spec)
    # a whole cycle: the actors step once per policy_delay updates, pi_par once per par_every
    cycle = update_cycle(twin)
    round_ = count_flops(lambda: [up.update(b) for _ in range(cycle)])
    out = {"update": round_ // cycle, "target": count_flops(lambda: up.par_target(b))}

    if not cfg.effective_alpha and cfg.method.fast_path:  # no penalty (ma-td3bc, awac)
        out["penalty"] = 0
    elif cfg.method.fast_path:
        out["penalty"] = count_flops(lambda: _penalty_backward(up, b, a_enc))
    elif cfg.method.critic:  # a critic loss of the method's own: its loss less the TD part
        y = torch.zeros(batch, device=device)
        whole = count_flops(lambda: cfg.method.critic_loss(up, b, a_enc, y))
        td = count_flops(
            lambda: (up.nets.critic(b.state, a_enc) - y).pow(2).mean(1).sum().backward()
        )
        out["penalty"] = whole - td
    out["actor"] = count_flops(lambda: cfg.method.actor_loss(up, b, a_enc)[0].backward())
    if cfg.uses_par_policy:
        tgt = up.par_target(b)
        r = torch.randn(batch, device=device)
        rows = slice(None) if not 0 < cfg.par_rows < batch else slice(0, cfg.par_rows)
        order = None if tgt.order is None else tgt.order[rows]
        out["par"] = count_flops(  # one step, on par_rows rows as the update takes it
            lambda: par_ppo_update(
                up.nets.par,
                up.par_opt,
                b.next_state[rows],
                tgt.k[rows],
                tgt.logp_old[rows],
                r[rows],
                b.has_next[rows],
                twin,
                order=order,
            )
        )
    up.nets.zero_grad(set_to_none=True)
    return out


def _penalty_backward(up: PLCQLUpdater, b, a_enc) -> None:
    """The fast path's penalty forward and backward, on the state block it shares with the
    TD step (``FastPath.critic_backward`` without the TD loss)."""
    path = up.path
    _, hs, leaf = path.penalty.state_block(b, a_enc)
    path.penalty.backward(b, a_enc, path.precision, path.compiled, None, leaf)
    hs.backward(leaf.grad)


def time_update(
    cfg: CoreConfig,
    spec: AgentSpec,
    batch: int,
    iters: int,
    warmup: int,
    device: str = "cpu",
    plain: bool = False,
) -> dict:
    """Median (and p90) ms per update over whole update cycles (``update_cycle``: at least
    ``iters`` updates), the target phase's and each phase's, on the fast path or
    (``plain``) Algorithm 1's plain path."""
    if plain:
        cfg = dataclasses.replace(cfg, implementation="plain")
    cfg = steady(cfg)
    up = PLCQLUpdater(cfg, spec, device=device, seed=0)
    t_prep = time.perf_counter()
    speed = up.prepare(batch)
    t_prep = time.perf_counter() - t_prep
    if not plain and ("auto" in (cfg.penalty_precision, cfg.compile) or cfg.compile):
        print(f"  {speed.summary()}  [set-up {t_prep:.1f} s]")
    b = random_batch(spec, batch, device)
    for _ in range(warmup):
        up.update(b)
    tgt = []
    res = None

    def one():
        nonlocal res
        res = up.update(b)

    cycle = update_cycle(cfg)
    full = cycle_seconds(one, cycle, iters, device)
    for _ in range(max(3, iters // 2)):
        _sync(device)
        t0 = time.perf_counter()
        up.par_target(b)
        _sync(device)
        tgt.append(time.perf_counter() - t0)
    med = statistics.median(full)
    fast = not plain and cfg.method.critic and cfg.method.fast_path
    phases = phase_ms(up, b, max(3, iters // 2), device) if fast else {}
    return {
        "impl": up.path.name,  # plain also for a method with a critic loss of its own
        "phase_ms": phases,
        "ms_per_update": 1e3 * med,
        "ms_p90": 1e3 * sorted(full)[int(0.9 * (len(full) - 1))],
        "cycle": cycle,
        "updates_timed": cycle * len(full),
        "updates_per_s": 1.0 / med,
        "target_phase_ms": 1e3 * statistics.median(tgt),
        "target_evals_per_transition": res.target_evals_per_transition,
        "speed": speed.to_dict(),
        "setup_s": t_prep,
    }


def _core_fields(args) -> dict:
    """``bench core``'s CoreConfig fields: its shape flags, then ``--set``."""
    kw = dict(
        variant=args.variant,
        ensemble_size=args.ensemble,
        critic_hidden=(args.hidden, args.hidden),
        actor_hidden=(args.hidden, args.hidden),
        cql_samples=args.samples,
        cql_sampling=args.sampling,
        share_actor=args.share_actor,
        penalty_precision=args.precision,
        compile=args.compile,
        input_norm=args.input_norm,
        bandit_reward=args.bandit_reward,
        par_agents=args.par_agents,
    )
    if args.variant == "fixed-k":
        kw["k"] = args.k or 1
    kw["par_warmup"] = 0  # steady state: the PAR policy's PPO step in every timed update
    kw.update(field_settings(args.set, "bench core"))  # any field, as train's --set
    return kw


def cmd_core(args) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.discrete:
        spec = AgentSpec.discrete_agents(
            args.agents, args.agents * args.obs, args.obs, args.num_actions
        )
    else:
        spec = AgentSpec.continuous(
            args.agents, args.agents * args.obs, args.obs, args.act, low=0.0, high=1.0
        )
    kw = _core_fields(args)
    cfg = CoreConfig(**kw).validate(spec.n_agents)
    shapes = dict(
        set=field_settings(args.set, "bench core"),
        agents=args.agents,
        batch=args.batch,
        ensemble=cfg.ensemble,
        hidden=args.hidden,
        samples=args.samples,
        sampling=args.sampling,
        obs=args.obs,
        act=args.act,
        discrete=args.discrete,
        threads=torch.get_num_threads(),
        device=args.device,
        precision=args.precision,
        compile=args.compile,
        input_norm=args.input_norm,
        bandit_reward=args.bandit_reward,
        par_agents=args.par_agents,
        torch=torch.__version__,
    )
    peak = matmul_peak_gflops(args.device)
    flops = update_flops(cfg, spec, args.batch, args.device)
    print(
        f"machine peak: {peak:.1f} GFLOP/s (a 2048^3 fp32 matmul, {torch.get_num_threads()} "
        f"threads, {args.device}); one update {flops['update'] / 1e9:.2f} GFLOP of matmuls"
    )
    runs = []
    impls = {"fast": [False], "plain": [True], "both": [False, True]}[args.impl]
    if args.versus:
        return _core_versus(args, cfg, spec, shapes, peak, flops, kw)
    for ref in impls:
        r = time_update(cfg, spec, args.batch, args.iters, args.warmup, args.device, ref)
        runs.append(r)
        sp = r["speed"]
        tag = (
            r["impl"]
            if r["impl"] == "plain"
            else (
                f"fast{'+compile' if sp['compile'] else ''}"
                f"{'+bf16' if sp['penalty_precision'] == 'bfloat16' else ''}"
            )
        )
        print(
            f"{args.variant:9s} n={args.agents:<3d} B={args.batch} E={cfg.ensemble} "
            f"H={args.hidden} M={args.samples} [{tag:17s}] "
            f"{r['ms_per_update']:8.2f} ms/update (p90 {r['ms_p90']:.2f})  "
            f"{r['updates_per_s']:7.2f} updates/s  target phase {r['target_phase_ms']:.2f} ms  "
            f"target evals/transition {r['target_evals_per_transition']}"
        )
        r["gflop"] = {k: v / 1e9 for k, v in flops.items()}
        print(
            f"  update: {_rate(flops['update'] / 1e9, r['ms_per_update'], peak)}; "
            f"target: {_rate(flops['target'] / 1e9, r['target_phase_ms'], peak)}"
        )
        for name, ms in r["phase_ms"].items():
            if name in flops and name != "target" and ms == ms:  # NaN: no such phase
                per = {
                    "actor": " (once per policy_delay updates)",
                    "par": f" (once per {cfg.par_every} updates)" if cfg.par_every > 1 else "",
                }.get(name, "")
                print(f"  {name}: {ms:.2f} ms, {_rate(flops[name] / 1e9, ms, peak)}{per}")
    out = {
        "variant": args.variant,
        "shapes": shapes,
        "runs": runs,
        "peak_gflops": peak,
        "gflop_per_update": flops["update"] / 1e9,
    }
    if len(runs) == 2:
        out["speedup_vs_plain"] = runs[1]["ms_per_update"] / runs[0]["ms_per_update"]
        print(f"speed-up over Algorithm 1's plain path: {out['speedup_vs_plain']:.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


def _core_versus(
    args,
    cfg: CoreConfig,
    spec: AgentSpec,
    shapes: dict,
    peak: float,
    flops: dict[str, int],
    given: dict,
) -> int:
    """``--versus FIELD=VALUE``: this configuration against the same with one core field
    changed, their updates alternated in one loop (so a busy host slows both alike) and
    the ratio of the medians reported."""

    field, _, raw = args.versus.partition("=")
    if not raw:
        raise SystemExit(f"bench core --versus: expected FIELD=VALUE, got {args.versus!r}")
    try:
        check_fields([field], "bench core --versus")
    except ConfigError as e:
        raise SystemExit(str(e)) from None
    import yaml

    # from the fields given, so another variant's own settings apply (``Variant.settings``)
    other = CoreConfig.from_dict({**given, field: yaml.safe_load(raw)})
    other = other.validate(spec.n_agents)
    cfgs = [steady(cfg), steady(other)]
    ups = [PLCQLUpdater(c, spec, device=args.device, seed=0) for c in cfgs]
    cycle = math.lcm(*(update_cycle(c) for c in cfgs))  # whole cycles of both, alternated
    for up in ups:
        up.prepare(args.batch)
    b = random_batch(spec, args.batch, args.device)
    for _ in range(args.warmup):
        for up in ups:
            up.update(b)
    times: list[list[float]] = [[], []]
    blocks = max(1, -(-2 * args.iters // cycle))
    for i in range(blocks):
        order = (0, 1) if i % 2 == 0 else (1, 0)
        for j in order:
            times[j] += cycle_seconds(partial(ups[j].update, b), cycle, cycle, args.device)
    med = [1e3 * statistics.median(t) for t in times]
    other_flops = update_flops(other, spec, args.batch, args.device)["update"]
    names = ["as given", f"{field}={raw}"]
    for name, ms, fl in zip(names, med, (flops["update"], other_flops)):
        print(
            f"{args.variant:9s} n={args.agents:<3d} {name:24s} {ms:8.2f} ms/update  "
            f"{_rate(fl / 1e9, ms, peak)}"
        )
    ratio = med[1] / med[0]
    print(
        f"{field}={raw} against as given: {ratio:.3f}x the time per update "
        f"({blocks * cycle} updates each, alternated in cycles of {cycle})"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "variant": args.variant,
                    "shapes": shapes,
                    "peak_gflops": peak,
                    "versus": args.versus,
                    "ms_per_update": med,
                    "ratio": ratio,
                },
                f,
                indent=2,
            )
    return 0


# ---- scaling with the number of agents ----------------------------------------------------
def update_cycle(cfg: CoreConfig) -> int:
    """Updates in which every phase runs at its own frequency: the actor step once per
    ``policy_delay`` updates, the PAR step once per ``par_every``. A time per update is a
    whole cycle's time over its length; the median of single updates would leave out the
    phases that do not run on most of them."""
    par = cfg.par_every if cfg.uses_par_policy else 1
    return math.lcm(max(1, cfg.policy_delay), max(1, par))


def steady(cfg: CoreConfig) -> CoreConfig:
    """``cfg`` past its PAR warm-up (``par_warmup`` 0), so that timed updates include the
    PAR policy's step as a long run's do; the warm-up changes no update's cost after it."""
    return dataclasses.replace(cfg, par_warmup=0) if cfg.par_warmup_updates else cfg


def cycle_seconds(update, cycle: int, iters: int, device: str) -> list[float]:
    """Seconds per update of ``ceil(iters / cycle)`` (at least one) consecutive cycles of
    ``cycle`` updates each, each cycle timed whole; ``update`` is one update."""
    out = []
    for _ in range(max(1, -(-iters // cycle))):
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(cycle):
            update()
        _sync(device)
        out.append((time.perf_counter() - t0) / cycle)
    return out


def _median_ms(fn, reps: int, device: str) -> float:
    """Median ms of ``reps`` calls of ``fn``, each timed alone."""
    return 1e3 * statistics.median(cycle_seconds(fn, 1, reps, device))


def phase_ms(up: PLCQLUpdater, b, reps: int, device: str) -> dict[str, float]:
    """Median ms of each phase of ``up``'s update on batch ``b``, each run alone as the
    update runs it: the PAR target, the penalty's forward and backward (with the state
    block it shares with the TD step), one actor step's loss and backward, and the PAR
    policy's PPO step (NaN without one)."""
    from plcql_ray.core.batch import encode_actions
    from plcql_ray.core.speed.ppo import par_ppo_update

    cfg, a_enc = up.cfg, encode_actions(b.actions, up.spec)
    out = {"target": _median_ms(lambda: up.par_target(b), reps, device)}

    def penalty_phase():  # as the update runs it: the state block shared with the TD step
        _penalty_backward(up, b, a_enc)
        up.nets.critic.zero_grad(set_to_none=True)

    out["penalty"] = _median_ms(penalty_phase, reps, device) if cfg.effective_alpha else 0.0

    def actor_phase():
        cfg.method.actor_loss(up, b, a_enc)[0].backward()
        up.nets.zero_grad(set_to_none=True)

    out["actor"] = _median_ms(actor_phase, reps, device)
    out["par"] = float("nan")
    if cfg.uses_par_policy:
        tgt = up.par_target(b)
        r = torch.randn(b.size, device=device)
        rows = slice(None) if not 0 < cfg.par_rows < b.size else slice(0, cfg.par_rows)
        order = None if tgt.order is None else tgt.order[rows]
        out["par"] = _median_ms(  # one step as the update runs it: on par_rows rows
            lambda: par_ppo_update(
                up.nets.par,
                up.par_opt,
                b.next_state[rows],
                tgt.k[rows],
                tgt.logp_old[rows],
                r[rows],
                b.has_next[rows],
                cfg,
                order=order,
            ),
            reps,
            device,
        )
    return out


def field_settings(pairs: list[str] | None, where: str) -> dict:
    """``--set FIELD=VALUE`` (repeatable) as ``train`` reads it: YAML values, every field
    name checked (``check_fields``); an error names ``where`` and the field."""
    import yaml

    out = {}
    for raw in pairs or []:
        field, sep, value = raw.partition("=")
        if not sep:
            raise SystemExit(f"{where} --set: expected FIELD=VALUE, got {raw!r}")
        out[field.strip()] = yaml.safe_load(value)
    try:
        check_fields(out, f"{where} --set")
    except ConfigError as e:
        raise SystemExit(str(e)) from None
    return out


def _point_setup(
    n: int, variant: str, m, a: dict, precision, compile_
) -> tuple[AgentSpec, CoreConfig]:
    """The spec and configuration of one ``bench scaling`` (or ``bench par``) point: n
    agents of ``a``'s shapes, the penalty and actor sums over ``m`` agents."""
    spec = AgentSpec.continuous(n, n * a["obs"], a["obs"], a["act"], low=0.0, high=1.0)
    cfg = CoreConfig(
        variant=variant,
        ensemble_size=a["ensemble"],
        critic_hidden=(a["hidden"],) * 2,
        actor_hidden=(a["hidden"],) * 2,
        cql_samples=a["samples"],
        penalty_precision=precision,
        compile=compile_,
        penalty_agents=m,
        actor_agents=m,
        **a.get("set", {}),
    ).validate(n)
    return spec, cfg


def scaling_point(n: int, variant: str, penalty: str, a: dict) -> dict:
    """One (n, variant, estimator) point, run in a fresh process: ms per update and its
    phases, peak memory, target evaluations per transition."""
    import resource

    if a["threads"]:
        torch.set_num_threads(a["threads"])
    device = a["device"]
    spec, cfg = _point_setup(
        n, variant, "all" if penalty == "exact" else a["sampled_m"], a, a["precision"], a["compile"]
    )
    cfg = steady(cfg)
    up = PLCQLUpdater(cfg, spec, device=device, seed=0)
    B = a["batch"]
    speed = up.prepare(B)
    b = random_batch(spec, B, device)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    for _ in range(a["warmup"]):
        up.update(b)
    res = None

    def full():
        nonlocal res
        res = up.update(b)

    reps = a["iters"]
    cycle = update_cycle(cfg)
    ms = 1e3 * statistics.median(cycle_seconds(full, cycle, reps, device))
    ph = phase_ms(up, b, max(3, reps // 2), device)
    target, pen, act, par = ph["target"], ph["penalty"], ph["actor"], ph["par"]
    if device.startswith("cuda"):
        peak_mb = torch.cuda.max_memory_allocated() / 2**20
    else:  # the process's peak resident set (this point ran in a fresh process)
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    fl = {k: v / 1e9 for k, v in update_flops(cfg, spec, B, device).items()}
    return {
        "agents": n,
        "variant": variant,
        "penalty": penalty,
        "gflop": fl,
        "ms_per_update": ms,
        "cycle": cycle,
        "target_ms": target,
        "penalty_ms": pen,
        "actor_ms": act,
        "actor_ms_per_update": act / cfg.policy_delay,
        "par_ms": par,
        "par_every": cfg.par_every if cfg.uses_par_policy else 1,
        "peak_mb": peak_mb,
        "target_evals_per_transition": res.target_evals_per_transition,
        "speed": f"{speed.penalty_precision}{'+compiled' if speed.compile else ''}",
    }


def cmd_scaling(args) -> int:
    """Cost of an update against the number of agents: every (n, variant, estimator)
    combination in its own fresh process (so peak memory is that point's), one run."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    agents = [int(x) for x in args.agents.split(",")]
    variants = args.variants.split(",")
    penalties = args.penalty.split(",")
    for v in variants:
        if v not in VARIANTS:
            print(
                f"error: --variants: unknown variant {v!r}; known: {', '.join(VARIANTS)}",
                file=sys.stderr,
            )
            return 2
    for p in penalties:
        if p not in ("exact", "sampled"):
            print(f"error: --penalty: expected exact and/or sampled, got {p!r}", file=sys.stderr)
            return 2
    a = {
        k: getattr(args, k)
        for k in (
            "threads",
            "device",
            "obs",
            "act",
            "ensemble",
            "hidden",
            "samples",
            "precision",
            "compile",
            "batch",
            "warmup",
            "iters",
            "sampled_m",
        )
    }
    a["set"] = field_settings(args.set, "bench scaling")
    if args.threads:
        torch.set_num_threads(args.threads)
    peak = matmul_peak_gflops(args.device)
    print(
        f"machine peak: {peak:.1f} GFLOP/s (a 2048^3 fp32 matmul, {torch.get_num_threads()} "
        f"threads, {args.device}); per phase: ms, then GFLOP/s and its % of that peak"
    )
    ctx = mp.get_context("spawn")
    points = [(n, v, p) for n in agents for v in variants for p in penalties]
    rounds: dict[tuple, list[dict]] = {pt: [] for pt in points}
    for i in range(args.rounds):  # every point once per round: a busy spell hits them alike
        for pt in points:
            with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as ex:
                r = ex.submit(scaling_point, *pt, a).result()
            rounds[pt].append(r)
            print(
                f"  round {i + 1}/{args.rounds}: n={pt[0]} {pt[1]} {pt[2]}: "
                f"{r['ms_per_update']:.1f} ms/update",
                flush=True,
            )
    print("each point's median round:" if args.rounds > 1 else "")
    rows = _median_rounds(points, rounds, peak)
    goals = scaling_goals(rows, peak)
    for line in goals["lines"]:
        print(line)
    out = {
        "shapes": {**a, "torch": torch.__version__},
        "peak_gflops": peak,
        "rows": rows,
        "goals": {k: v for k, v in goals.items() if k != "lines"},
    }
    if args.rounds > 1:  # a busy host only ever adds time: the fastest round is the floor
        fastest = scaling_goals(fastest_rounds(rows), peak)
        print("the same ratios from each point's fastest round (PAR step: its median round's):")
        for line in fastest["lines"]:
            print(line)
        out["goals_fastest_round"] = {k: v for k, v in fastest.items() if k != "lines"}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    if args.plot:
        plot_scaling(rows, args.plot)
    return 0


def _median_rounds(points: list[tuple], rounds: dict[tuple, list[dict]], peak: float) -> list[dict]:
    """Each point's median round, printed with its phases' GFLOP/s and share of ``peak``."""
    print(
        f"{'n':>3} {'variant':8} {'penalty':8} {'ms/upd':>8} {'target':>7} {'penalty':>8} "
        f"{'actor':>7} {'PAR':>6} {'peak MB':>8} {'evals':>5}  speed"
    )
    rows = []
    for n, v, p in points:
        runs = sorted(rounds[(n, v, p)], key=lambda r: r["ms_per_update"])
        r = runs[(len(runs) - 1) // 2]
        r["ms_per_update_rounds"] = [x["ms_per_update"] for x in rounds[(n, v, p)]]
        rows.append(r)
        print(
            f"{n:>3} {v:8} {p:8} {r['ms_per_update']:8.1f} {r['target_ms']:7.1f} "
            f"{r['penalty_ms']:8.1f} {r['actor_ms']:7.1f} {r['par_ms']:6.1f} "
            f"{r['peak_mb']:8.0f} {r['target_evals_per_transition']:>5}  {r['speed']}",
            flush=True,
        )
        g = r["gflop"]
        phases = [
            ("update", r["ms_per_update"]),
            ("target", r["target_ms"]),
            ("penalty", r["penalty_ms"]),
            ("actor", r["actor_ms"]),
            ("par", r["par_ms"]),
        ]
        r["gflops"] = {k: g[k] / (t / 1e3) for k, t in phases if k in g and t > 0}
        r["fraction_of_peak"] = {k: v / peak for k, v in r["gflops"].items()}
        print(
            "      "
            + "; ".join(
                f"{k} {r['gflops'][k]:.1f} GFLOP/s ({100 * r['fraction_of_peak'][k]:.0f}%)"
                for k in r["gflops"]
            ),
            flush=True,
        )
    return rows


def fastest_rounds(rows: list[dict]) -> list[dict]:
    """The rows with each point's fastest round as its time (a busy host only adds)."""
    return [{**r, "ms_per_update": min(r["ms_per_update_rounds"])} for r in rows]


def scaling_goals(rows: list[dict], peak: float | None = None) -> dict:
    """The scale issue's ratios, from one run's rows.

    Beside each time ratio stands the same ratio of the two updates' counted work
    (``gflop``): at equal matmul efficiency the time ratio is the work ratio, so it is
    the most a ratio can reach unless one side runs nearer the machine's peak than the
    other. With ``peak`` (GFLOP/s) the PAR step's line gives its floor, its counted work
    at that peak."""

    def row(n, v, p):
        return next(
            (r for r in rows if (r["agents"], r["variant"], r["penalty"]) == (n, v, p)), None
        )

    def ms(n, v, p):
        r = row(n, v, p)
        return r["ms_per_update"] if r else None

    def work(n, v, p):
        r = row(n, v, p)
        return (r.get("gflop") or {}).get("update") if r else None

    def ratio(num, den, name, text, goal=""):
        """``num / den`` of time (and of work where both rows counted it)."""
        t_num, t_den = ms(*num), ms(*den)
        if not (t_num and t_den):
            return None
        out[name] = t_num / t_den
        w_num, w_den = work(*num), work(*den)
        extra = []
        if w_num and w_den:
            out[name.replace("_over_", "_over_work_", 1)] = w_num / w_den
            extra.append(f"work {w_num / w_den:.2f}x")
        if goal:
            extra.append(goal)
        return f"{text} {t_num / t_den:.2f}x" + (f" ({'; '.join(extra)})" if extra else "")

    ns = sorted({r["agents"] for r in rows})
    out: dict = {"lines": []}
    lo, hi = ns[0], ns[-1]
    for p in ("exact", "sampled"):
        a, b = ms(lo, "plcql", p), ms(hi, "plcql", p)
        if a and b:
            out[f"plcql_{p}_n{hi}_over_n{lo}"] = b / a
            out["lines"].append(
                f"plcql ({p}): n = {hi} costs {b / a:.2f}x n = {lo}"
                + (" (goal <= 3x)" if p == "sampled" else "")
            )
        if 12 in ns:
            line = ratio(
                (12, "spacql", p),
                (12, "plcql", p),
                f"spacql_over_plcql_n12_{p}",
                f"n = 12 ({p}): spacql / plcql =",
                "goal >= 3x" if p == "sampled" else "",
            )
            if line:
                out["lines"].append(line)
    # per n: PLCQL against SPaCQL and against k = n, and the PAR step's time and share
    for n in ns:
        for p in ("exact", "sampled"):
            parts = [
                x
                for x in (
                    ratio(
                        (n, "spacql", p),
                        (n, "plcql", p),
                        f"spacql_over_plcql_n{n}_{p}",
                        "spacql / plcql",
                    ),
                    ratio(
                        (n, "plcql", p),
                        (n, "k-n", p),
                        f"plcql_over_kn_n{n}_{p}",
                        "plcql / k-n",
                        "goal <= 1.05x",
                    ),
                )
                if x
            ]
            q, r = ms(n, "plcql", p), row(n, "plcql", p)
            par = r.get("par_ms") if r else None
            if q and par:
                every = r.get("par_every", 1)  # the step runs once per `every` updates
                out[f"par_share_n{n}_{p}"] = par / every / q
                floor = ""
                par_work = (r.get("gflop") or {}).get("par")
                if peak and par_work:
                    out[f"par_floor_ms_n{n}_{p}"] = 1e3 * par_work / peak
                    floor = f", its work at the peak {1e3 * par_work / peak:.1f} ms"
                once = f" once per {every} updates" if every > 1 else ""
                parts.append(
                    f"PAR step {par:.1f} ms{once} = {100 * par / every / q:.0f}% of the "
                    f"update{floor} (goals <= 3 ms, <= 10%)"
                )
            if parts:
                out["lines"].append(f"n = {n} ({p}): " + "; ".join(parts))
    return out


def cmd_goals(args) -> int:
    """The goal ratios of a saved ``bench scaling --json`` run, printed again (with the
    work ratios beside them), without measuring anything."""
    try:
        with open(args.file) as f:
            d = json.load(f)
        rows, peak = d["rows"], d.get("peak_gflops")
        every = (d.get("shapes", {}).get("set") or {}).get("par_every", 1)
        rows = [{"par_every": every, **r} for r in rows]  # a run's --set, where rows lack it
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        print(
            f"error: {args.file}: expected the JSON of `bench scaling --json` (with 'rows'): {e}",
            file=sys.stderr,
        )
        return 2
    print(f"{args.file}: machine peak {peak:.1f} GFLOP/s" if peak else args.file)
    print("each point's median round:" if any("ms_per_update_rounds" in r for r in rows) else "")
    for line in scaling_goals(rows, peak)["lines"]:
        print(line)
    if all(r.get("ms_per_update_rounds") for r in rows):
        print("from each point's fastest round:")
        for line in scaling_goals(fastest_rounds(rows), peak)["lines"]:
            print(line)
    return 0


def par_matmul_replay(par, x: torch.Tensor, epochs: int):
    """The matmuls of ``core.speed.ppo.par_ppo_update`` alone, on copies of the PAR policy's
    own weights and the same contexts: per epoch each head's forward (``addmm``), its
    weight gradients (``g.t() @ h``) and its hidden gradients (``g @ W``), and nothing
    else (no activations, losses or optimiser). Its time bounds the step's from below
    while the step's math (epochs, full batch, both heads) stays as it is."""
    from torch import nn

    heads = []
    for net in (par.policy.net, par.value.net):
        lins = [m for m in net if isinstance(m, nn.Linear)]
        heads.append([(m.weight.detach().clone(), m.bias.detach().clone()) for m in lins])
    xs = x.detach().clone()

    def replay():
        for _ in range(epochs):
            for layers in heads:
                hs = [xs]
                for w, b in layers:
                    hs.append(torch.addmm(b, hs[-1], w.t()))
                g = hs[-1]
                for i in range(len(layers) - 1, -1, -1):
                    g.t() @ hs[i]
                    if i:
                        g = g @ layers[i][0]

    return replay


def _par_point(n: int, args) -> dict:
    """One ``bench par`` point: the step and its replay at n agents, alternated."""
    from plcql_ray.core.speed.ppo import par_ppo_update

    # the step does not depend on the penalty's precision or compilation
    spec, cfg = _point_setup(n, "plcql", 1, vars(args), "float32", False)
    up = PLCQLUpdater(cfg, spec, device=args.device, seed=0)
    b = random_batch(spec, args.batch, args.device)
    for _ in range(2):
        up.update(b)
    tgt = up.par_target(b)
    r = torch.randn(args.batch, device=args.device)

    def step():
        par_ppo_update(
            up.nets.par,
            up.par_opt,
            b.next_state,
            tgt.k,
            tgt.logp_old,
            r,
            b.has_next,
            cfg,
            order=tgt.order,
        )

    replay = par_matmul_replay(up.nets.par, up.nets.par.features(b.next_state), cfg.ppo_epochs)
    gflop, replay_gflop = count_flops(step) / 1e9, count_flops(replay) / 1e9
    best = {"step": float("inf"), "matmuls": float("inf")}
    for _ in range(args.reps):
        for name, fn in (("step", step), ("matmuls", replay)):
            _sync(args.device)
            t0 = time.perf_counter()
            fn()
            _sync(args.device)
            best[name] = min(best[name], 1e3 * (time.perf_counter() - t0))
    return {
        "agents": n,
        "step_ms": best["step"],
        "matmuls_ms": best["matmuls"],
        "gflop": gflop,
        "replay_gflop": replay_gflop,
    }


def cmd_par(args) -> int:
    """The PAR policy's PPO step at ``bench scaling``'s shapes against its own matmuls
    replayed alone, the two alternated, each point's fastest of ``--reps``; with the step's
    counted work, each one's GFLOP/s and fraction of the machine's peak (measured in the
    same run), and the step's floor at that peak."""
    if args.threads:
        torch.set_num_threads(args.threads)
    # the peak before and after the points (a shared host's speed drifts within minutes);
    # every fraction is of the higher, so a drift can only understate them
    before = max(matmul_peak_gflops(args.device) for _ in range(3))
    pts = [int(v) for v in args.agents.split(",")]
    rows = [_par_point(n, args) for n in pts]
    after = max(matmul_peak_gflops(args.device) for _ in range(3))
    peak = max(before, after)
    print(
        f"peak: {peak:.1f} GFLOP/s (a 2048^3 fp32 matmul, {torch.get_num_threads()} "
        f"threads, best of 3 before the points ({before:.1f}) and after ({after:.1f})); "
        f"fastest of {args.reps} alternated reps, ms:"
    )
    for row in rows:
        row["floor_ms"] = 1e3 * row["gflop"] / peak
        print(
            f"n = {row['agents']}: PAR step {row['step_ms']:.2f} "
            f"({_rate(row['gflop'], row['step_ms'], peak)}); its matmuls alone "
            f"{row['matmuls_ms']:.2f} ({_rate(row['replay_gflop'], row['matmuls_ms'], peak)}), "
            f"{row['matmuls_ms'] / row['step_ms']:.0%} of the step; "
            f"the step's work at the peak {row['floor_ms']:.2f}",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {
                    "peak_gflops": peak,
                    "peak_before": before,
                    "peak_after": after,
                    "threads": torch.get_num_threads(),
                    "reps": args.reps,
                    "rows": rows,
                },
                f,
                indent=1,
            )
    return 0


def plot_scaling(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for v in dict.fromkeys(r["variant"] for r in rows):
        for p, ls in (("exact", "-"), ("sampled", "--")):
            pts = sorted(
                (r["agents"], r["ms_per_update"])
                for r in rows
                if r["variant"] == v and r["penalty"] == p
            )
            if pts:
                ax.plot(*zip(*pts), ls, marker="o", label=f"{v} ({p})")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ns = sorted({r["agents"] for r in rows})
    ax.set_xticks(ns, [str(n) for n in ns])
    ax.set_xlabel("agents n")
    ax.set_ylabel("ms per update")
    ax.set_title("update cost against the number of agents")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_algo(args) -> int:
    """Updates/s through ``algo.train()`` against the bare core update, same shapes, one run."""
    import os
    import tempfile

    import ray

    from plcql_ray.algorithm import PLCQLConfig
    from plcql_ray.data.collect import collect

    if args.threads:
        torch.set_num_threads(args.threads)
    tmp = tempfile.mkdtemp(prefix="plcql-bench-")
    path = os.path.join(tmp, "spread-random")
    collect("mpe/spread", "random", args.transitions, path, seed=0, progress=False)
    training = dict(
        variant=args.variant,
        ensemble_size=args.ensemble,
        penalty_precision=args.precision,
        compile=args.compile,
    )
    ray.init(
        address="local",
        num_cpus=max(4, args.num_learners + 2),
        include_dashboard=False,
        log_to_driver=False,
    )
    from ray.data import DataContext

    DataContext.get_current().enable_progress_bars = False
    cfg = (
        PLCQLConfig()
        .dataset(path)
        .training(
            train_batch_size_per_learner=args.batch,
            updates_per_iteration=args.updates_per_iteration,
            **training,
        )
        .learners(num_learners=args.num_learners)
        .debugging(seed=0)
    )
    algo = cfg.build_algo()
    algo.train()  # warm-up (and compilation, if any)
    t0 = time.perf_counter()
    learner = []
    for _ in range(args.iters):
        r = algo.train()["learners"]["default_policy"]
        learner.append(r)
    wall = time.perf_counter() - t0
    algo_rate = args.iters * args.updates_per_iteration / wall
    wait = statistics.mean(r["perf/data_wait_frac"] for r in learner)
    spec = cfg.agent_spec()
    algo.stop()
    ray.shutdown()
    core_cfg = CoreConfig(**training).validate(spec.n_agents)
    core = time_update(
        core_cfg, spec, args.batch, max(10, args.updates_per_iteration), 3 if args.compile else 2
    )
    out = {
        "algo_updates_per_s": algo_rate,
        "core_updates_per_s": core["updates_per_s"],
        "ratio": algo_rate / core["updates_per_s"],
        "data_wait_frac": wait,
        "shapes": {
            "batch": args.batch,
            "ensemble": core_cfg.ensemble,
            "agents": spec.n_agents,
            "num_learners": args.num_learners,
            "compile": args.compile,
            "precision": args.precision,
        },
    }
    print(
        f"algo.train(): {algo_rate:.2f} updates/s   core update: {core['updates_per_s']:.2f} "
        f"updates/s   ratio {out['ratio']:.2f}   data wait {100 * wait:.2f}% of learner time"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


def cmd_smax_eval(args) -> int:
    """Evaluation throughput on a SMAX map: episodes/s of the one-env loop against the
    vectorised one at several batch sizes, with the same decentralised torch actors the
    learners evaluate (random weights: the cost of a battle does not depend on them).
    Compilation is excluded (one warm-up episode batch per setting)."""
    import torch

    from plcql_ray.behaviour.rollout import task_env
    from plcql_ray.core.networks import DiscreteActors
    from plcql_ray.core.spec import AgentSpec
    from plcql_ray.envs import get_task
    from plcql_ray.envs.rollout import episode_outcomes, vector_outcomes

    torch.set_num_threads(1)
    task = get_task(f"smax/{args.map}")
    sp = task.spec
    spec = AgentSpec.discrete_agents(
        sp.n_agents, sp.state_size, max(sp.obs_sizes), max(sp.num_actions)
    )
    actor = DiscreteActors(spec, (64, 64)).eval()

    @torch.no_grad()
    def one(o, legal, rng):
        return actor(torch.as_tensor(o)[None], torch.as_tensor(legal)[None]).argmax(-1)[0].numpy()

    @torch.no_grad()
    def batch(o, legal, rng):
        return actor(torch.as_tensor(o), torch.as_tensor(legal)).argmax(-1).numpy()

    rows = []
    tenv = task_env(task)
    episode_outcomes(tenv, one, 2, seed=0)
    t = time.perf_counter()
    r, _ = episode_outcomes(tenv, one, args.episodes_single, seed=1)
    dt = time.perf_counter() - t
    rows.append(
        {"envs": 1, "loop": "one env", "episodes": len(r), "episodes_per_s": round(len(r) / dt, 2)}
    )
    for b in args.envs:
        vec = task.make_vec_env(b, seed=0)
        vector_outcomes(vec, batch, b, seed=0)
        t = time.perf_counter()
        r, _, steps = vector_outcomes(vec, batch, args.episodes, seed=1)
        dt = time.perf_counter() - t
        rows.append(
            {
                "envs": b,
                "loop": "vectorised",
                "episodes": len(r),
                "episodes_per_s": round(len(r) / dt, 2),
                "env_steps_per_s": round(steps / dt),
            }
        )
    base = rows[0]["episodes_per_s"]
    print(f"{'loop':<11} {'envs':>5} {'episodes':>9} {'episodes/s':>11} {'vs one env':>11}")
    for x in rows:
        print(
            f"{x['loop']:<11} {x['envs']:>5} {x['episodes']:>9} {x['episodes_per_s']:>11} "
            f"{x['episodes_per_s'] / base:>10.1f}x"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"map": args.map, "rows": rows}, f, indent=2)
    return 0


def _add_point_shapes(p: argparse.ArgumentParser) -> None:
    """The shapes of a ``bench scaling`` point, shared by ``bench par``."""
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--ensemble", type=int, default=10)
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--samples", type=int, default=10)
    p.add_argument("--obs", type=int, default=18)
    p.add_argument("--act", type=int, default=5)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m plcql_ray.bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    _add_update_commands(sub)
    _add_other_commands(sub)
    return p


def _add_set(parser, text: str) -> None:
    parser.add_argument("--set", action="append", metavar="FIELD=VALUE", help=text)


def _add_update_commands(sub) -> None:
    """The update's timings: core and scaling."""
    c = sub.add_parser("core", help="time one core update at given shapes")
    c.add_argument("--agents", type=int, default=3)
    c.add_argument("--variant", choices=VARIANTS, default="plcql")
    c.add_argument("--k", type=int, default=None, help="fixed-k: agents replaced")
    c.add_argument("--batch", type=int, default=1024)
    c.add_argument("--ensemble", type=int, default=None, help="default: 10 (2 for cfcql)")
    c.add_argument("--hidden", type=int, default=64)
    c.add_argument("--samples", type=int, default=10, help="counterfactual samples M")
    c.add_argument("--sampling", choices=["uniform", "uniform+policy"], default="uniform")
    c.add_argument("--obs", type=int, default=18, help="observation size per agent")
    c.add_argument("--act", type=int, default=5, help="action size per agent (continuous)")
    c.add_argument("--discrete", action="store_true")
    c.add_argument("--num-actions", type=int, default=10)
    c.add_argument("--share-actor", action="store_true")
    c.add_argument(
        "--bandit-reward",
        default="paper",
        choices=["paper", "sign-aware", "lower-confidence", "coverage-priced"],
        help="the PAR policy's reward (coverage-priced adds its coverage model)",
    )
    c.add_argument(
        "--par-agents",
        choices=["uniform", "scored"],
        default="uniform",
        help="which agents a'(k) replaces: a uniform k-subset, or one the PAR "
        "policy scores (Plackett-Luce)",
    )
    c.add_argument(
        "--input-norm",
        choices=["dataset", "batch", "none"],
        default="dataset",
        help="critic/actor input normalisation (batch: CFCQL's BatchNorm)",
    )
    c.add_argument("--iters", type=int, default=20)
    c.add_argument("--warmup", type=int, default=3)
    c.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    c.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    c.add_argument("--impl", choices=["fast", "plain", "both"], default="fast")
    c.add_argument(
        "--precision",
        choices=["auto", "float32", "bfloat16"],
        default="float32",
        help="penalty matmul precision (auto: bf16 where native and faster)",
    )
    c.add_argument(
        "--compile",
        nargs="?",
        const=True,
        default=False,
        type=_compile_arg,
        help="torch.compile the penalty (`--compile auto`: where measured faster)",
    )
    c.add_argument("--json", default=None, help="write the figures to this file")
    c.add_argument(
        "--versus",
        default=None,
        metavar="FIELD=VALUE",
        help="time against the same configuration with one core training field "
        "changed (e.g. par_agents=scored), updates alternated in one loop",
    )
    _add_set(c, "any training field, as train's --set (repeatable), e.g. --set par_every=4")
    c.set_defaults(fn=cmd_core)

    sc = sub.add_parser("scaling", help="update cost against the number of agents")
    sc.add_argument("--agents", default="3,6,12,24")
    sc.add_argument("--variants", default="plcql,spacql,k-n")
    sc.add_argument(
        "--penalty",
        default="exact,sampled",
        help="exact and/or sampled (penalty_agents = actor_agents = --sampled-m)",
    )
    sc.add_argument("--sampled-m", type=int, default=1)
    _add_set(sc, "any training field for every point, as train's --set (repeatable)")
    _add_point_shapes(sc)
    sc.add_argument("--iters", type=int, default=10)
    sc.add_argument("--warmup", type=int, default=3)
    sc.add_argument("--threads", type=int, default=0)
    sc.add_argument("--device", default="cpu")
    sc.add_argument("--precision", default="auto", choices=("auto", "float32", "bfloat16"))
    sc.add_argument("--compile", type=_compile_arg, default="auto")
    sc.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="measure every point this many times, the points interleaved, and "
        "report each point's median round (for a busy host); the goal "
        "ratios are printed again from each point's fastest round",
    )
    sc.add_argument("--json")
    sc.add_argument("--plot")
    sc.set_defaults(fn=cmd_scaling)


def _add_other_commands(sub) -> None:
    """The rest: goals, the PAR step, algo.train() and the comparisons."""
    gl = sub.add_parser(
        "goals",
        help="a saved `bench scaling --json` run's goal ratios, "
        "with the work ratios that bound them",
    )
    gl.add_argument("file", help="e.g. docs/scaling_epyc_avx512.json")
    gl.set_defaults(fn=cmd_goals)
    pp = sub.add_parser(
        "par",
        help="the PAR policy's PPO step against its own matmuls "
        "replayed alone, beside the machine's peak",
    )
    pp.add_argument("--agents", default="3,6,12,24")
    _add_point_shapes(pp)
    pp.add_argument("--reps", type=int, default=50)
    pp.add_argument("--threads", type=int, default=0)
    pp.add_argument("--device", default="cpu")
    pp.add_argument("--json")
    pp.set_defaults(fn=cmd_par)
    g = sub.add_parser("algo", help="updates/s through algo.train() vs the core, same shapes")
    g.add_argument("--variant", choices=VARIANTS, default="plcql")
    g.add_argument("--batch", type=int, default=1024)
    g.add_argument("--ensemble", type=int, default=None)
    g.add_argument("--transitions", type=int, default=20_000)
    g.add_argument("--iters", type=int, default=4, help="timed train() iterations")
    g.add_argument("--updates-per-iteration", type=int, default=25)
    g.add_argument("--num-learners", type=int, default=0)
    g.add_argument("--precision", choices=["auto", "float32", "bfloat16"], default="float32")
    g.add_argument("--compile", nargs="?", const=True, default=False, type=_compile_arg)
    g.add_argument("--threads", type=int, default=0)
    g.add_argument("--json", default=None)
    g.set_defaults(fn=cmd_algo)
    se = sub.add_parser(
        "smax-eval", help="SMAX evaluation episodes/s: one env against vectorised battles"
    )
    se.add_argument("--map", default="2s3z")
    se.add_argument(
        "--envs",
        type=lambda v: [int(x) for x in v.split(",")],
        default=[16, 64, 128],
        help="batch sizes, comma-separated",
    )
    se.add_argument("--episodes", type=int, default=256, help="per vectorised setting")
    se.add_argument("--episodes-single", type=int, default=32)
    se.add_argument("--json", help="write the rows here")
    se.set_defaults(fn=cmd_smax_eval)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
