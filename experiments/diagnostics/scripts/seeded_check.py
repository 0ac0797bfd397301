"""The command line the side-by-side checks share (``*_against_*.py``): the other code's
checkout, a number of seeds, each seed's largest relative difference from ``one_seed``,
and exit 1 where any is above the limit."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def seeded_check(
    doc: str, src_help: str, one_seed: Callable[[str, int], float], limit: float = 1e-4
) -> int:
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("src", help=src_help)
    p.add_argument("--seeds", type=int, default=3)
    args = p.parse_args()
    worst = max(one_seed(args.src, s) for s in range(args.seeds))
    print(f"largest relative difference {worst:.2e}")
    return 0 if worst < limit else 1
