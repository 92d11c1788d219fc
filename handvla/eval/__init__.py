"""Evaluation: held-out prediction metrics, the grasp benchmark, dataset diversity."""
