"""Evaluation: the paper's metrics and ablation, baselines, calibration, pass/stop scores and the report."""
