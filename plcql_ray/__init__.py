"""plcql_ray: distributed PLCQL (offline MARL with a learned partial-action-replacement policy).

``plcql_ray.Policy.load(path)`` gives a trained run's actors without Ray
(``plcql_ray.policy``); the entry points are ``python -m plcql_ray.train``, ``tune``,
``experiments``, ``evaluate``, ``export``, ``data`` and ``bench``.
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "Policy":  # imported on first use: `import plcql_ray` stays light
        from plcql_ray.policy import Policy

        return Policy
    raise AttributeError(f"module 'plcql_ray' has no attribute {name!r}")
