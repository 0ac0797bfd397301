"""A grid run in parts: ``--only`` (or cells added to the file) with ``--resume`` adds a
part to the same output, the runner resumes only unfinished parts, a changed cell is
refused, and the report reads every part. No Ray: the trials are written by hand in
the layout Tune leaves (params.json, result.json)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from plcql_ray.core.config import ConfigError
from plcql_ray.experiments.runner import plan_parts
from plcql_ray.experiments.spec import GRID_FILE, grid_parts, load_experiment, select_cells

ROOT = Path(__file__).parents[2]
FILE = ROOT / "experiments" / "studies" / "budget_tag_omar_expert_50k.yaml"  # 3 x 3 cells


def _grid(out: Path, exp, parts) -> dict:
    """The grid file the runner writes for ``parts`` (as plan_parts returned them)."""
    ran = {n for p in parts for n in p["cells"]}
    meta = {
        "name": exp.name,
        "file": exp.path,
        "protocol": exp.protocol.name,
        "datasets": {"mpe/tag-omar|expert": "/data/expert-small"},
        "cells": [c.to_dict() for c in exp.cells if c.name in ran],
        "parts": parts,
        "file_cells": [c.name for c in exp.cells],
    }
    (out / GRID_FILE).write_text(json.dumps(meta))
    return meta


def _trial(out: Path, part_dir: str, cell, iterations: int, score: float = 50.0) -> None:
    """A trial folder as Tune writes it, ``iterations`` of the cell's iterations done."""
    d = out / part_dir / f"{cell.name}_00000"
    d.mkdir(parents=True)
    (d / "params.json").write_text(json.dumps({"cell": cell.to_dict()}))
    every = cell.trial["eval_every"]
    target = cell.trial["num_updates"] // every
    rows = [
        {
            "training_iteration": it,
            "time_total_s": 10.0 * it,
            "eval": {"iteration": it, "score_mean": score},
            "learners": {"default_policy": {"num_updates": it * every}},
            "experiment": {"iterations": target, "cpus": 1.0},
        }
        for it in range(1, iterations + 1)
    ]
    (d / "result.json").write_text("\n".join(json.dumps(r) for r in rows) + "\n")


def test_parts_are_added_resumed_and_refused_as_the_cells_say(tmp_path):
    whole = load_experiment(FILE)
    target = whole.cells[0].trial["num_updates"] // whole.cells[0].trial["eval_every"]
    cfcql = select_cells(whole, "variant=cfcql")

    # a fresh start of a part: one part, named after the grid, holding what --only names
    parts, todo = plan_parts(tmp_path, {}, cfcql, whole.cells, "variant=cfcql")
    assert (
        parts
        == todo
        == [{"dir": whole.name, "only": "variant=cfcql", "cells": [c.name for c in cfcql.cells]}]
    )
    meta = _grid(tmp_path, whole, parts)
    for c in cfcql.cells:
        _trial(tmp_path, whole.name, c, target)

    # the same --only again: finished, nothing to run
    assert plan_parts(tmp_path, meta, cfcql, whole.cells, "variant=cfcql")[1] == []
    # a wider --only: only the cells no part holds yet, as part 2
    wider = select_cells(whole, "variant=cfcql|cfcql-bc")
    parts, todo = plan_parts(tmp_path, meta, wider, whole.cells, "variant=cfcql|cfcql-bc")
    bc = [c.name for c in whole.cells if c.label == "cfcql-bc"]
    assert todo == [{"dir": f"{whole.name}-part2", "only": "variant=cfcql|cfcql-bc", "cells": bc}]
    assert [p["dir"] for p in parts] == [whole.name, f"{whole.name}-part2"]
    meta = _grid(tmp_path, whole, parts)
    _trial(
        tmp_path,
        f"{whole.name}-part2",
        next(c for c in whole.cells if c.label == "cfcql-bc"),
        target - 1,
    )  # interrupted

    # the whole file: part 2 resumes (it is unfinished), the rest (plcql) is part 3
    parts, todo = plan_parts(tmp_path, meta, whole, whole.cells, None)
    assert [p["dir"] for p in todo] == [f"{whole.name}-part2", f"{whole.name}-part3"]
    assert todo[1]["cells"] == [c.name for c in whole.cells if c.label == "plcql"]
    assert todo[1]["only"] is None
    assert sorted(n for p in parts for n in p["cells"]) == sorted(c.name for c in whole.cells)
    # a selection that part 2 does not touch leaves it alone
    only_s0 = select_cells(whole, "variant=cfcql,seed=0")
    assert plan_parts(tmp_path, meta, only_s0, whole.cells, "variant=cfcql,seed=0")[1] == []

    # a seed added to the file is a new part; a cell run with settings the file no
    # longer has is refused, naming it
    from dataclasses import replace

    more = replace(whole, cells=whole.cells + [replace(whole.cells[0], seed=7)])
    assert plan_parts(tmp_path, meta, more, more.cells)[1][-1]["cells"][-1].endswith("-s7")
    changed = [
        replace(c, training={**c.training, "alpha": 5.0}) if c.label == "cfcql" else c
        for c in whole.cells
    ]
    with pytest.raises(
        ConfigError,
        match=r"experiment file changed .*"
        r"mpe-tag-omar-expert-cfcql-s0 \(and 2 more\)",
    ):
        plan_parts(tmp_path, meta, replace(whole, cells=changed), changed)

    # a fresh start (no --resume) into an output whose first part exists is refused
    with pytest.raises(ConfigError, match=r"exists \(use --resume"):
        plan_parts(tmp_path, {}, whole, whole.cells)


def test_a_grid_file_without_parts_is_one_part_named_after_the_grid():
    whole = load_experiment(FILE)
    meta = {"name": whole.name, "cells": [c.to_dict() for c in whole.cells[:2]]}
    assert grid_parts(meta) == [
        {"dir": whole.name, "only": None, "cells": [c.name for c in whole.cells[:2]]}
    ]


def test_the_report_reads_every_part_and_names_each_command(tmp_path):
    from plcql_ray.experiments.report import write_report

    whole = load_experiment(FILE)
    target = whole.cells[0].trial["num_updates"] // whole.cells[0].trial["eval_every"]
    parts = [
        {
            "dir": whole.name,
            "only": "variant=cfcql",
            "cells": [c.name for c in whole.cells if c.label == "cfcql"],
        },
        {
            "dir": f"{whole.name}-part2",
            "only": "variant=cfcql-bc",
            "cells": [c.name for c in whole.cells if c.label == "cfcql-bc"],
        },
    ]
    _grid(tmp_path, whole, parts)
    for part, score in zip(parts, (70.0, 110.0)):
        for c in whole.cells:
            if c.name in part["cells"]:
                _trial(tmp_path, part["dir"], c, target, score)
    md = write_report(tmp_path).read_text()
    rows = {
        line.split("|")[3].strip(): line
        for line in md.splitlines()
        if line.startswith("| mpe/tag-omar | expert |") and "/3 |" in line
    }
    assert set(rows) == {"cfcql", "cfcql-bc"}  # plcql never ran: not in the report
    assert "| 3/3 | 70.0 ± 0.0 |" in rows["cfcql"]
    assert "| 3/3 | 110.0 ± 0.0 |" in rows["cfcql-bc"]
    assert "this grid's datasets: scale `small` (the file's `trial` override)" in md
    assert (
        "- not run: 3 of the file's 9 cells (mpe-tag-omar-expert-plcql-s0, "
        "mpe-tag-omar-expert-plcql-s1, mpe-tag-omar-expert-plcql-s2)" in md
    )
    assert (
        f"--output {tmp_path} --only 'variant=cfcql'`, " in md
        and f"--output {tmp_path} --resume --only 'variant=cfcql-bc'` then" in md
    )


def _card(path: Path, content: str) -> Path:
    """A dataset folder whose card records one shard's decoded-value digest."""
    path.mkdir(parents=True, exist_ok=True)
    (path / "card.json").write_text(
        json.dumps(
            {
                "shards": [
                    {"file": "part-00000.parquet", "sha256": "a" * 64, "content_sha256": content}
                ]
            }
        )
    )
    return path


def test_a_report_records_its_trials_and_another_output_adopts_them(tmp_path):
    """``report`` writes every finished trial to trials.jsonl; ``--adopt`` of that file
    in a new output keeps those trials as a part of their own (never run again), runs
    only the rest, and the new report gives the adopted cells the same numbers."""
    from dataclasses import replace

    from plcql_ray.experiments.report import (
        TRIALS_FILE,
        RunRecord,
        dataset_digest,
        read_records,
        write_records,
        write_report,
    )
    from plcql_ray.experiments.runner import _check_adopted_data, adopt_records

    whole = load_experiment(FILE)
    target = whole.cells[0].trial["num_updates"] // whole.cells[0].trial["eval_every"]
    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir()
    data = _card(tmp_path / "expert-small", "c" * 64)
    cfcql = [c for c in whole.cells if c.label == "cfcql"]
    parts = [
        {
            "dir": whole.name,
            "only": "variant=cfcql|cfcql-bc",
            "cells": [c.name for c in whole.cells if c.label != "plcql"],
        }
    ]
    meta = _grid(first, whole, parts)
    meta["datasets"] = {"mpe/tag-omar|expert": str(data)}
    meta["machine"] = "machine A"
    (first / GRID_FILE).write_text(json.dumps(meta))
    for c, score in zip(cfcql, (60.0, 70.0, 80.0)):
        _trial(first, whole.name, c, target, score)
    bc0 = next(c for c in whole.cells if c.label == "cfcql-bc")
    _trial(first, whole.name, bc0, target - 1)  # unfinished: not recorded
    write_report(first)
    recs = read_records(first / TRIALS_FILE)
    assert [r.cell.name for r in recs] == [c.name for c in cfcql]
    digest = dataset_digest(str(data), "content_sha256")
    assert {(r.machine, r.dataset_sha256) for r in recs} == {("machine A", digest)}
    assert [r.score(3) for r in recs] == [60.0, 70.0, 80.0]
    assert RunRecord.from_dict(recs[0].to_dict()) == recs[0]  # the line round-trips

    # a new output: the finished cfcql trials are adopted, the rest is one part to run
    adopted = adopt_records(first / TRIALS_FILE, whole, whole.cells, held=set())
    assert [r.cell.name for r in adopted] == [c.name for c in cfcql]
    assert (
        adopt_records(first / TRIALS_FILE, whole, whole.cells, held={cfcql[0].name})[0].cell.name
        == cfcql[1].name
    )
    _check_adopted_data(adopted, {("mpe/tag-omar", "expert"): str(data)}, "src")
    part = {
        "dir": f"{whole.name}-adopted",
        "adopted_from": str(first / TRIALS_FILE),
        "only": None,
        "cells": [r.cell.name for r in adopted],
    }
    second.mkdir()
    parts, todo = plan_parts(second, {}, whole, whole.cells, None, [part])
    assert [p["dir"] for p in todo] == [f"{whole.name}-part2"]  # the adopted part: never
    assert todo[0]["cells"] == [c.name for c in whole.cells if c.label != "cfcql"]
    assert todo[0]["adopt"] == str(first / TRIALS_FILE)
    meta2 = _grid(second, whole, parts)
    meta2["datasets"] = {"mpe/tag-omar|expert": str(data)}
    (second / GRID_FILE).write_text(json.dumps(meta2))
    (second / part["dir"]).mkdir()
    write_records(adopted, second / part["dir"] / TRIALS_FILE)
    for c in whole.cells:
        if c.label != "cfcql":
            _trial(second, f"{whole.name}-part2", c, target, 100.0)
    md = write_report(second).read_text()
    row = next(line for line in md.splitlines() if "| cfcql |" in line)
    assert "| 3/3 | 70.0 ± 10.0 |" in row and "| 60.0 70.0 80.0 |" in row
    assert f"--output {second} --adopt {first / TRIALS_FILE}` then" in md  # one command
    assert "- adopted: 3 finished trials from" in md and "run on: machine A" in md
    assert len(read_records(second / TRIALS_FILE)) == 9  # adopted ones carried on too
    # a finished grid with nothing new: plan_parts runs nothing, the adopted part included
    assert plan_parts(second, meta2, whole, whole.cells)[1] == []

    # other data, or a cell the file now has under other settings: refused, named
    other = str(_card(tmp_path / "other", "d" * 64))
    with pytest.raises(
        ConfigError,
        match=rf"trained on data whose decoded values have "
        rf"SHA-256 {digest}; .* has {dataset_digest(other, 'content_sha256')}",
    ):
        _check_adopted_data(adopted, {("mpe/tag-omar", "expert"): other}, "src")
    changed = [
        replace(c, training={**c.training, "alpha": 5.0}) if c.label == "cfcql" else c
        for c in whole.cells
    ]
    with pytest.raises(
        ConfigError,
        match=r"mpe-tag-omar-expert-cfcql-s0 ran with other "
        r"settings .*\(training.alpha\)",
    ):
        adopt_records(first / TRIALS_FILE, replace(whole, cells=changed), changed, set())
    bad = tmp_path / "bad.jsonl"
    bad.write_text((first / TRIALS_FILE).read_text() + '{"cell": 1}\n')
    with pytest.raises(ConfigError, match=r"bad.jsonl:4: not a trial record"):
        read_records(bad)
    with pytest.raises(ConfigError, match=r"--adopt .*missing.jsonl: no such file"):
        adopt_records(tmp_path / "missing.jsonl", whole, whole.cells, set())
