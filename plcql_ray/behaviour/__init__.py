"""Behaviour policies: the compact online trainer, shipped weights, rollouts."""
