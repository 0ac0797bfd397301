"""The installed environment packages are the ones the shipped behaviour bundles, and so
the datasets and reference returns, were made with.

A new release of an environment package is a different environment: mpe2 1.2 renamed
every scenario (``simple_spread_v3`` -> ``simple_spread_v4``) and changed observations,
and a MuJoCo minor release may change contact dynamics. pyproject.toml pins them; this
test fails when the pin and the bundles' records drift apart.
"""

from __future__ import annotations

import json
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import pytest

import plcql_ray

WEIGHTS = Path(plcql_ray.__file__).parent / "behaviour" / "weights"
# the packages that define the dynamics; pettingzoo is the API around them (its version
# is recorded, not pinned)
DYNAMICS = ("mpe2", "mujoco", "gymnasium", "gymnasium-robotics", "jaxmarl", "jax", "jaxlib")


def _recorded() -> list[tuple[str, str, str]]:
    out = []
    for f in sorted(WEIGHTS.glob("*.json")):
        packages = json.loads(f.read_text()).get("packages", {})
        out += [(f.name, p, v) for p, v in packages.items() if p in DYNAMICS]
    return out


def test_bundles_record_their_packages():
    names = {f.name for f in WEIGHTS.glob("*.json")}
    assert names, "no behaviour bundles shipped"
    assert {name for name, _, _ in _recorded()} == names


@pytest.mark.parametrize("bundle,package,recorded", _recorded())
def test_installed_dynamics_package_is_the_recorded_one(bundle, package, recorded):
    try:
        installed = version(package)
    except PackageNotFoundError:
        pytest.skip(f"{package} not installed (optional extra)")
    assert installed == recorded, (
        f"{bundle} was made with {package} {recorded}, but {installed} is installed: "
        f"pin {package}=={recorded} in pyproject.toml or retrain the bundle"
    )
