"""The benchmark commands run and report what they promise (their figures are not
asserted: speed belongs in `python -m plcql_ray.bench`, not in timed tests)."""

from __future__ import annotations

import json

from plcql_ray import bench


def test_scaling_reports_every_combination_phases_and_goals(tmp_path):
    out = tmp_path / "scaling.json"
    rc = bench.main(
        [
            "scaling",
            "--agents",
            "2,4",
            "--variants",
            "plcql,spacql",
            "--penalty",
            "exact,sampled",
            "--batch",
            "32",
            "--ensemble",
            "2",
            "--hidden",
            "8",
            "--samples",
            "2",
            "--iters",
            "2",
            "--warmup",
            "1",
            "--precision",
            "float32",
            "--compile",
            "false",
            "--threads",
            "1",
            "--json",
            str(out),
            "--plot",
            str(tmp_path / "s.png"),
        ]
    )
    assert rc == 0
    d = json.loads(out.read_text())
    combos = {(r["agents"], r["variant"], r["penalty"]) for r in d["rows"]}
    assert combos == {
        (n, v, p) for n in (2, 4) for v in ("plcql", "spacql") for p in ("exact", "sampled")
    }
    for r in d["rows"]:
        assert r["ms_per_update"] > 0 and r["penalty_ms"] > 0 and r["peak_mb"] > 0
        # the target's evaluations per transition: 1 for PLCQL, n for SPaCQL
        assert r["target_evals_per_transition"] == (1 if r["variant"] == "plcql" else r["agents"])
        # every phase's work and its rate beside the machine's measured peak
        assert set(r["gflops"]) >= {"update", "target", "penalty", "actor"}
        assert ("par" in r["gflops"]) == (r["variant"] == "plcql")
        for k, v in r["gflops"].items():
            assert v > 0 and r["fraction_of_peak"][k] == v / d["peak_gflops"]
    assert d["peak_gflops"] > 0
    assert "plcql_sampled_n4_over_n2" in d["goals"]
    ms = {(r["agents"], r["variant"], r["penalty"]): r["ms_per_update"] for r in d["rows"]}
    assert (
        d["goals"]["spacql_over_plcql_n4_sampled"]
        == ms[(4, "spacql", "sampled")] / ms[(4, "plcql", "sampled")]
    )
    # beside each time ratio, the same ratio of the counted work, and the PAR step's floor
    work = {(r["agents"], r["variant"], r["penalty"]): r["gflop"]["update"] for r in d["rows"]}
    assert (
        d["goals"]["spacql_over_work_plcql_n4_sampled"]
        == work[(4, "spacql", "sampled")] / work[(4, "plcql", "sampled")]
    )
    par = next(
        r for r in d["rows"] if (r["agents"], r["variant"], r["penalty"]) == (2, "plcql", "exact")
    )
    assert d["goals"]["par_floor_ms_n2_exact"] == 1e3 * par["gflop"]["par"] / d["peak_gflops"]
    assert (tmp_path / "s.png").stat().st_size > 5000


def test_goals_reprints_a_saved_runs_ratios_and_refuses_other_files(tmp_path, capsys):
    """``bench goals FILE``: a saved scaling run's goal lines, work ratios included, from
    its JSON alone; a file that is not one is refused by name."""
    rows = [
        {
            "agents": 3,
            "variant": v,
            "penalty": "sampled",
            "ms_per_update": ms,
            "par_ms": 5.0 if v == "plcql" else float("nan"),
            "ms_per_update_rounds": [ms],
            "gflop": {"update": w, **({"par": 0.3} if v == "plcql" else {})},
        }
        for v, ms, w in (("plcql", 50.0, 4.0), ("spacql", 45.0, 3.8), ("k-n", 40.0, 3.6))
    ]
    f = tmp_path / "run.json"
    f.write_text(json.dumps({"rows": rows, "peak_gflops": 150.0}))
    assert bench.main(["goals", str(f)]) == 0
    out = capsys.readouterr().out
    assert "spacql / plcql 0.90x (work 0.95x)" in out
    assert "plcql / k-n 1.25x (work 1.11x; goal <= 1.05x)" in out
    assert "PAR step 5.0 ms = 10% of the update, its work at the peak 2.0 ms" in out
    assert "from each point's fastest round:" in out
    rows[0]["par_every"] = 4  # the step once per 4 updates: a quarter of it per update
    f.write_text(json.dumps({"rows": rows, "peak_gflops": 150.0}))
    assert bench.main(["goals", str(f)]) == 0
    assert "PAR step 5.0 ms once per 4 updates = 2% of the update" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text('{"shapes": {}}')
    assert bench.main(["goals", str(bad)]) == 2
    assert f"{bad}: expected the JSON of `bench scaling --json`" in capsys.readouterr().err


def test_core_versus_times_both_configurations_alternated(tmp_path, capsys):
    """``bench core --versus FIELD=VALUE``: both settings timed in one loop, the ratio
    of their medians reported; an unknown field is refused by name."""
    out = tmp_path / "versus.json"
    rc = bench.main(
        [
            "core",
            "--variant",
            "plcql",
            "--agents",
            "3",
            "--batch",
            "32",
            "--ensemble",
            "2",
            "--hidden",
            "8",
            "--samples",
            "2",
            "--iters",
            "3",
            "--warmup",
            "1",
            "--threads",
            "1",
            "--versus",
            "par_agents=scored",
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    d = json.loads(out.read_text())
    assert len(d["ms_per_update"]) == 2 and all(ms > 0 for ms in d["ms_per_update"])
    assert d["ratio"] == d["ms_per_update"][1] / d["ms_per_update"][0]
    assert "par_agents=scored against as given" in capsys.readouterr().out
    import pytest

    with pytest.raises(
        SystemExit, match=r"--versus: unknown field\(s\) .alhpa. \(did you mean .alpha.\?\)"
    ):
        bench.main(["core", "--batch", "32", "--iters", "1", "--versus", "alhpa=1"])


def test_core_takes_any_field_with_set_as_train_does(tmp_path, monkeypatch):
    """``bench core --set FIELD=VALUE``: the timed learner runs with the field (the PAR
    step every 2nd update on 8 rows here), recorded in the JSON; a misspelt field is
    refused by name; ``--versus variant=...`` gives the other method its own settings."""
    from plcql_ray.core.update import PLCQLUpdater

    built = []
    real_init = PLCQLUpdater.__init__

    def recording_init(self, cfg, *a, **k):
        built.append(cfg)
        real_init(self, cfg, *a, **k)

    monkeypatch.setattr(PLCQLUpdater, "__init__", recording_init)
    out = tmp_path / "core.json"
    small = [
        "--agents",
        "3",
        "--batch",
        "32",
        "--ensemble",
        "2",
        "--hidden",
        "8",
        "--samples",
        "2",
        "--iters",
        "2",
        "--warmup",
        "1",
        "--threads",
        "1",
    ]
    rc = bench.main(
        ["core", *small, "--set", "par_every=2", "--set", "par_rows=8", "--json", str(out)]
    )
    assert rc == 0
    assert built and all(c.par_every == 2 and c.par_rows == 8 for c in built)
    assert json.loads(out.read_text())["shapes"]["set"] == {"par_every": 2, "par_rows": 8}
    import pytest

    with pytest.raises(
        SystemExit, match=r"unknown field\(s\) .par_evry. \(did you mean .par_every.\?\)"
    ):
        bench.main(["core", *small, "--set", "par_evry=2"])
    built.clear()
    assert bench.main(["core", *small, "--variant", "cfcql", "--versus", "variant=ma-td3bc"]) == 0
    assert {(c.variant, c.policy_delay, c.tau) for c in built} >= {
        ("cfcql", 5, 0.01),
        ("ma-td3bc", 2, 0.005),
    }


def test_core_times_every_baseline_with_its_own_loss(tmp_path, capsys):
    """Methods without the counterfactual penalty (ma-td3bc, awac) and with a critic loss
    of their own (macql, iql, maicq: the plain path, tagged so) time and count their
    FLOPs."""
    small = [
        "--agents",
        "2",
        "--batch",
        "16",
        "--hidden",
        "8",
        "--samples",
        "2",
        "--iters",
        "1",
        "--warmup",
        "1",
        "--threads",
        "1",
        "--precision",
        "float32",
        "--compile",
        "false",
    ]
    for variant, extra in (
        ("ma-td3bc", []),
        ("macql", []),
        ("iql", []),
        ("omar", []),
        ("awac", ["--discrete", "--num-actions", "3"]),
        ("maicq", ["--discrete", "--num-actions", "3"]),
    ):
        out = tmp_path / f"{variant}.json"
        assert bench.main(["core", *small, *extra, "--variant", variant, "--json", str(out)]) == 0
        d = json.loads(out.read_text())
        plain = variant in ("macql", "iql", "maicq")
        assert d["runs"][0]["impl"] == ("plain" if plain else "fast")
        assert d["gflop_per_update"] > 0 and d["runs"][0]["ms_per_update"] > 0
    assert "[plain" in capsys.readouterr().out


def test_scaling_rounds_report_each_points_median_round(tmp_path, capsys):
    """``--rounds 3``: every point measured three times, the reported row is the round
    with the median time, the per-n goal lines name the PAR step's share, and the goals
    are given again from each point's fastest round."""
    out = tmp_path / "rounds.json"
    rc = bench.main(
        [
            "scaling",
            "--agents",
            "2",
            "--variants",
            "plcql",
            "--penalty",
            "sampled",
            "--batch",
            "32",
            "--ensemble",
            "2",
            "--hidden",
            "8",
            "--samples",
            "2",
            "--iters",
            "2",
            "--warmup",
            "1",
            "--precision",
            "float32",
            "--compile",
            "false",
            "--threads",
            "1",
            "--rounds",
            "3",
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    d = json.loads(out.read_text())
    assert len(d["rows"]) == 1
    for r in d["rows"]:
        assert len(r["ms_per_update_rounds"]) == 3
        assert r["ms_per_update"] == sorted(r["ms_per_update_rounds"])[1]
    assert (
        d["goals"]["par_share_n2_sampled"] == d["rows"][0]["par_ms"] / d["rows"][0]["ms_per_update"]
    )
    # and again from the fastest round
    assert d["goals_fastest_round"]["par_share_n2_sampled"] == d["rows"][0]["par_ms"] / min(
        d["rows"][0]["ms_per_update_rounds"]
    )
    assert "PAR step" in capsys.readouterr().out


def test_scaling_refuses_unknown_variants(capsys):
    assert bench.main(["scaling", "--variants", "plcql,nope"]) == 2
    assert "unknown variant 'nope'" in capsys.readouterr().err


def test_flop_count_of_a_matmul_and_of_an_update():
    import torch

    a, b = torch.randn(30, 40), torch.randn(40, 50)
    assert bench.count_flops(lambda: a @ b) == 2 * 30 * 40 * 50
    from plcql_ray.core.config import CoreConfig
    from plcql_ray.core.spec import AgentSpec

    spec = AgentSpec.continuous(3, 12, 4, 2, low=0.0, high=1.0)
    cfg = CoreConfig(
        ensemble_size=2, critic_hidden=(8, 8), actor_hidden=(8,), par_hidden=(8,), cql_samples=2
    )
    f = bench.update_flops(cfg, spec, 16)
    assert f["penalty"] > f["target"] > 0 and f["update"] > f["penalty"]
    # the penalty scales with the batch (twice the rows, twice the work)
    f2 = bench.update_flops(cfg, spec, 32)
    assert 1.9 < f2["penalty"] / f["penalty"] < 2.1


def test_performance_pages_work_table_is_the_saved_runs():
    """docs/performance.md's table of time and work ratios is what `bench goals` computes
    from the scaling run it cites (fastest rounds, sampled terms), to its rounding."""
    import re
    from pathlib import Path

    root = Path(__file__).parents[1]
    d = json.loads((root / "docs/scaling_epyc_avx512.json").read_text())
    rows = [{**r, "ms_per_update": min(r["ms_per_update_rounds"])} for r in d["rows"]]
    g = bench.scaling_goals(rows, d["peak_gflops"])
    page = (root / "docs/performance.md").read_text()
    table = page[page.index("**What the counted work allows.**") :]
    found = re.findall(
        r"^\| (\d+) \| ([\d.]+)x \(([\d.]+)x\) \| ([\d.]+)x \(([\d.]+)x\) \| "
        r"([\d.]+) \(([\d.]+)\) \| ([\d.]+)% \|$",
        table,
        re.M,
    )
    assert [int(f[0]) for f in found] == [3, 6, 12, 24]
    for f in found:
        n = int(f[0])
        kn = next(
            r for r in rows if (r["agents"], r["variant"], r["penalty"]) == (n, "k-n", "sampled")
        )
        par = next(
            r for r in rows if (r["agents"], r["variant"], r["penalty"]) == (n, "plcql", "sampled")
        )
        want = [
            g[f"spacql_over_plcql_n{n}_sampled"],
            g[f"spacql_over_work_plcql_n{n}_sampled"],
            g[f"plcql_over_kn_n{n}_sampled"],
            g[f"plcql_over_work_kn_n{n}_sampled"],
            par["par_ms"],
            g[f"par_floor_ms_n{n}_sampled"],
        ]
        assert [float(x) for x in f[1:7]] == [
            round(w, 2 if i < 4 else 1) for i, w in enumerate(want)
        ], n
        assert float(f[7]) == round(100 * par["gflop"]["par"] / kn["gflop"]["update"], 1)


def test_par_replays_exactly_the_steps_matmuls(tmp_path, capsys):
    # the replay is the step's arithmetic without the rest: the same counted work, at
    # every n; the figures come with the machine's peak
    out = tmp_path / "par.json"
    assert (
        bench.main(
            [
                "par",
                "--agents",
                "2,5",
                "--batch",
                "64",
                "--ensemble",
                "2",
                "--hidden",
                "8",
                "--samples",
                "2",
                "--reps",
                "2",
                "--threads",
                "1",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    d = json.loads(out.read_text())
    assert [r["agents"] for r in d["rows"]] == [2, 5] and d["peak_gflops"] > 0
    for r in d["rows"]:
        assert r["gflop"] > 0 and r["replay_gflop"] == r["gflop"]
        assert r["step_ms"] > 0 and r["matmuls_ms"] > 0
        assert r["floor_ms"] == 1e3 * r["gflop"] / d["peak_gflops"]
    assert d["rows"][1]["gflop"] > d["rows"][0]["gflop"]  # the context grows with n
    assert "its matmuls alone" in capsys.readouterr().out


def test_a_time_per_update_covers_whole_cycles_of_every_phase(monkeypatch):
    """An update's time is whole cycles' over their length: with the actors every 5th
    update and the PAR step every 4th, a cycle is 20 updates and the time per update
    includes a 20th of the slow updates; the median of single updates (the cheap ones)
    would leave them out. The PAR warm-up is skipped so the PAR step is timed at all."""
    import time as _time

    from plcql_ray.core.config import CoreConfig

    cfg = CoreConfig(variant="plcql", par_every=4).validate(3)
    assert bench.update_cycle(cfg) == 20
    assert bench.update_cycle(CoreConfig(variant="k-n", par_every=4).validate(3)) == 5
    assert bench.update_cycle(CoreConfig(variant="ma-td3bc").validate(3)) == 2
    warm = CoreConfig(variant="plcql", bandit_reward="coverage-priced").validate(3)
    assert warm.par_warmup_updates == 750 and bench.steady(warm).par_warmup_updates == 0

    clock = [0.0]  # a fake clock: an update takes 1 s, every 5th 6 s
    calls = [0]

    def update():
        calls[0] += 1
        clock[0] += 6.0 if calls[0] % 5 == 0 else 1.0

    monkeypatch.setattr(_time, "perf_counter", lambda: clock[0])
    per = bench.cycle_seconds(update, 5, 12, "cpu")
    assert calls[0] == 15 and per == [2.0, 2.0, 2.0]  # (4 x 1 + 6) / 5, three cycles
    assert bench.cycle_seconds(update, 20, 1, "cpu") == [2.0]  # at least one cycle


def test_core_times_whole_cycles_and_counts_their_flops(tmp_path):
    """``bench core --set par_every=2``: the JSON says the cycle (lcm of policy_delay 5
    and 2) and that whole cycles were timed; the update's FLOPs are a cycle's mean, so
    skipping the PAR step on half the updates lowers them by half the step's."""
    out = tmp_path / "core.json"
    small = "--agents 3 --batch 32 --ensemble 2 --hidden 8 --samples 2 --warmup 1 --threads 1"
    assert bench.main(["core", *small.split(), "--iters", "3", "--json", str(out)]) == 0
    every = json.loads(out.read_text())
    run = every["runs"][0]
    assert run["cycle"] == 5 and run["updates_timed"] == 5
    assert (
        bench.main(
            ["core", *small.split(), "--iters", "3", "--set", "par_every=2", "--json", str(out)]
        )
        == 0
    )
    half = json.loads(out.read_text())
    assert half["runs"][0]["cycle"] == 10 and half["runs"][0]["updates_timed"] == 10
    from plcql_ray.core.config import CoreConfig
    from plcql_ray.core.spec import AgentSpec

    args = bench.build_parser().parse_args(["core", *small.split()])
    spec = AgentSpec.continuous(3, 3 * args.obs, args.obs, args.act, low=0.0, high=1.0)
    cfg = CoreConfig(**bench._core_fields(args)).validate(3)
    par = bench.update_flops(cfg, spec, 32)["par"]
    assert abs(every["gflop_per_update"] - half["gflop_per_update"] - par / 2e9) < 1e-6
