"""Evaluation: the paper's metrics over held-out chairs, speed benchmarks, stress runs and checks
of the exported model file."""
