"""The RLlib glue (new API stack, ray 2.60): config, algorithm, learner, RLModule."""

from plcql_ray.algorithm.plcql import PLCQL, PLCQLConfig

__all__ = ["PLCQL", "PLCQLConfig"]
