"""cluster/: the launcher YAML passes Ray's own validation; KubeRay manifests are complete."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

CLUSTER = Path(__file__).parents[2] / "cluster"


def test_launcher_yaml_passes_ray_validation():
    from ray.autoscaler._private.util import prepare_config, validate_config

    cfg = yaml.safe_load((CLUSTER / "ray-cluster.yaml").read_text())
    validate_config(prepare_config(copy.deepcopy(cfg)))  # raises on any schema error
    assert cfg["head_node_type"] in cfg["available_node_types"]
    assert any("pip install" in c and "-e" in c for c in cfg["setup_commands"])
    bad = copy.deepcopy(cfg)
    bad["max_workers"] = "many"
    with pytest.raises(Exception, match="not of type 'integer'"):
        validate_config(prepare_config(bad))


def _container(template):
    containers = template["spec"]["containers"]
    assert containers and all("image" in c and "name" in c for c in containers)
    return containers[0]


def _check_cluster_spec(spec):
    head = spec["headGroupSpec"]
    assert isinstance(head["rayStartParams"], dict)
    _container(head["template"])
    groups = spec["workerGroupSpecs"]
    assert groups
    for g in groups:
        assert {"groupName", "rayStartParams", "template"} <= set(g)
        assert g["minReplicas"] <= g["replicas"] <= g["maxReplicas"]
        c = _container(g["template"])
        assert "nvidia.com/gpu" in c["resources"]["limits"]  # a GPU worker group
        assert {"name": "RAY_AUTH_MODE", "value": "token"} in c["env"]


def test_kuberay_raycluster_manifest():
    doc = yaml.safe_load((CLUSTER / "kuberay-raycluster.yaml").read_text())
    assert doc["apiVersion"] == "ray.io/v1" and doc["kind"] == "RayCluster"
    assert doc["metadata"]["name"]
    _check_cluster_spec(doc["spec"])


def test_kuberay_rayjob_manifest_runs_the_trainer():
    doc = yaml.safe_load((CLUSTER / "kuberay-rayjob.yaml").read_text())
    assert doc["apiVersion"] == "ray.io/v1" and doc["kind"] == "RayJob"
    assert doc["spec"]["entrypoint"].startswith("python -m plcql_ray.train ")
    assert "--num-gpus-per-learner 1" in doc["spec"]["entrypoint"]
    _check_cluster_spec(doc["spec"]["rayClusterSpec"])
    # the entrypoint's flags are the trainer's own
    from plcql_ray.train import build_parser

    build_parser().parse_args(doc["spec"]["entrypoint"].split()[3:])
