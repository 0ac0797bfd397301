"""Algorithm 1's plain path (``core.algorithm``) against the speed package's fast path:
every method and every option that changes the update's route, several updates from one
seed, the same metrics and parameters to float rounding; and the plain path training with
the speed package unimportable."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import pytest
import torch

from plcql_ray.core.batch import random_batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.methods import METHODS
from plcql_ray.core.update import PLCQLUpdater
from tests.golden import CASES, SMALL

# bf16 rounds differently by design; every other case must agree (the methods with a
# critic loss of their own run the plain path either way)
AGREE = [c for c in CASES if "bf16" not in c[0] and METHODS[c[2].get("variant", "plcql")].fast_path]


def _run(spec, fields, implementation, updates=8):
    torch.manual_seed(0)
    up = PLCQLUpdater(
        CoreConfig(**{**SMALL, **fields, "implementation": implementation}), spec, seed=0
    )
    g = torch.Generator().manual_seed(1)
    metrics = [up.update(random_batch(spec, 64, seed=g)).metrics() for _ in range(updates)]
    return up, metrics


@pytest.mark.parametrize("name,spec,fields", AGREE, ids=[c[0] for c in AGREE])
def test_the_plain_and_fast_paths_agree(name, spec, fields):
    fast, mf = _run(spec, fields, "fast")
    plain, mp = _run(spec, fields, "plain")
    assert fast.path.name == "fast" and plain.path.name == "plain"
    for i, (a, b) in enumerate(zip(mf, mp)):
        assert a.keys() == b.keys()
        for k in a:
            if k.startswith("perf/"):
                continue
            x, y = a[k], b[k]
            assert (math.isnan(x) and math.isnan(y)) or x == pytest.approx(y, rel=1e-4, abs=1e-5), (
                f"update {i}: {k} fast {x} plain {y}"
            )
    for (n, p), q in zip(fast.nets.named_parameters(), plain.nets.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5, msg=lambda m, n=n: f"{n}: {m}")


def test_the_plain_path_trains_without_the_speed_package():
    """With ``plcql_ray.core.speed`` unimportable, a plain-path learner runs 60 updates of
    PLCQL on a fixed batch: its TD error falls by a fifth or more, the actors and the PAR
    policy move, and nothing of the speed package was loaded."""
    code = textwrap.dedent("""
        import sys
        sys.modules["plcql_ray.core.speed"] = None  # any import of it raises
        import torch
        from plcql_ray.core.batch import random_batch
        from plcql_ray.core.config import CoreConfig
        from plcql_ray.core.spec import AgentSpec
        from plcql_ray.core.update import PLCQLUpdater

        spec = AgentSpec.continuous(3, 12, 4, 2)
        cfg = CoreConfig(implementation="plain", critic_hidden=(32, 32), actor_hidden=(32,),
                         par_hidden=(16,), ensemble_size=4, alpha=0.1)
        up = PLCQLUpdater(cfg, spec, seed=0)
        b = random_batch(spec, 128, seed=3)
        actor0 = [p.detach().clone() for p in up.nets.actor.parameters()]
        par0 = [p.detach().clone() for p in up.nets.par.parameters()]
        td = [up.update(b).metrics()["losses/critic_td"] for _ in range(60)]
        moved = lambda a, m: any(not torch.equal(x, y) for x, y in zip(a, m.parameters()))
        assert up.speed.penalty_precision == "float32" and not up.speed.compile
        loaded = [m for m in sys.modules if m.startswith("plcql_ray.core.speed.")]
        print(td[0], sum(td[-5:]) / 5, moved(actor0, up.nets.actor), moved(par0, up.nets.par),
              loaded)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    first, last, actor_moved, par_moved, loaded = p.stdout.split(maxsplit=4)
    assert float(last) < 0.8 * float(first), (first, last)
    assert actor_moved == "True" and par_moved == "True"
    assert loaded.strip() == "[]"
