"""plcql_ray: distributed PLCQL (offline MARL with a learned partial-action-replacement policy)."""

__version__ = "0.1.0"
