"""Finding the cluster to join: a `ray start` address that no longer answers is skipped."""

from __future__ import annotations

import socket

from plcql_ray import ray_setup


def test_a_dead_recorded_cluster_is_not_joined(monkeypatch, capsys):
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        dead = f"127.0.0.1:{s.getsockname()[1]}"
    monkeypatch.setattr("ray._private.utils.read_ray_address", lambda *a, **k: dead)
    assert ray_setup._ray_start_cluster_address() is None
    assert "does not answer" in capsys.readouterr().out


def test_a_live_recorded_cluster_is_joined(monkeypatch):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        live = f"127.0.0.1:{s.getsockname()[1]}"
        monkeypatch.setattr("ray._private.utils.read_ray_address", lambda *a, **k: live)
        assert ray_setup._ray_start_cluster_address() == live
