"""Inference: raw-state prediction, trajectory output, the openpi-compatible policy server and
chunk execution on a robot."""
