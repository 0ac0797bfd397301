"""PLCQL math in plain PyTorch (no Ray anywhere below here)."""
