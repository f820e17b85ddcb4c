"""Evaluation: the paper's metrics and ablation, baselines, calibration, pass/stop scores and the report.

* :func:`run_evaluation` / :class:`EvaluationConfig` -> :class:`Evaluation`: everything on the test
  split (``tlprob evaluate``); :func:`write_report` renders it as HTML and JSON.
* The ablation (:mod:`~tlprob.evaluation.ablation`): :func:`evaluation_sets` of causal windows,
  :func:`point_errors`, :func:`ablation_tables`, :class:`ParticleMedian` point forecasts.
* Baselines: :class:`ConstantVelocity`, :class:`ConstantAcceleration`, :class:`IDM` (fitted by
  :func:`fit_idm`).
* Calibration (from :mod:`tlprob.inference.calibration`): :class:`Recalibrator` of forecast intervals
  at :data:`LEVELS`, Platt scaling (:func:`fit_platt`, :func:`apply_platt`); :func:`fit_calibration`
  fits the :class:`~tlprob.inference.calibration.Calibration` a forecaster applies (``tlprob
  calibrate``); the logistic dilemma-zone :class:`LogisticStopModel`.
* Pass/stop at yellow onset: :func:`pass_stop`, :func:`passstop_scores`, :func:`passstop_counts`.
* Metrics, pure functions of forecasts and truth (m, m/s): the paper's :data:`METRICS` (MAE, TWAE,
  ADN), :func:`crps`, :func:`energy_score`, :func:`pit`, :func:`central_interval_coverage`,
  :func:`brier`, :func:`expected_calibration_error`, :func:`reliability`, :func:`auc`,
  :func:`cluster_bootstrap_ci`.
"""

from tlprob.evaluation.ablation import EvaluationSet, ParticleMedian, ablation_tables, evaluation_sets, point_errors
from tlprob.evaluation.baselines import IDM, ConstantAcceleration, ConstantVelocity, IDMParams, fit_idm
from tlprob.evaluation.calibrate import fit_calibration, write_calibrated_models
from tlprob.evaluation.calibration import LogisticStopModel
from tlprob.evaluation.evaluate import (
    RECALIBRATION_GROUPS,
    Evaluation,
    EvaluationConfig,
    evaluated_splits,
    event_probabilities,
    format_passstop_counts,
    pass_stop,
    passstop_counts,
    passstop_scores,
    pooled_coverage,
    run_evaluation,
    worst_coverage_deviation,
)
from tlprob.evaluation.metrics import (
    METRICS,
    adn,
    auc,
    brier,
    central_interval_coverage,
    cluster_bootstrap_ci,
    crps,
    energy_score,
    expected_calibration_error,
    mae,
    pit,
    reliability,
    twae,
)
from tlprob.evaluation.report import write_report
from tlprob.inference.calibration import LEVELS, Recalibrator, apply_platt, fit_platt
from tlprob.inference.request import causal_requests

__all__ = [
    "ConstantAcceleration",
    "ConstantVelocity",
    "Evaluation",
    "EvaluationConfig",
    "EvaluationSet",
    "IDM",
    "IDMParams",
    "LEVELS",
    "LogisticStopModel",
    "METRICS",
    "ParticleMedian",
    "RECALIBRATION_GROUPS",
    "Recalibrator",
    "ablation_tables",
    "adn",
    "apply_platt",
    "auc",
    "brier",
    "causal_requests",
    "central_interval_coverage",
    "cluster_bootstrap_ci",
    "crps",
    "energy_score",
    "evaluated_splits",
    "evaluation_sets",
    "event_probabilities",
    "expected_calibration_error",
    "fit_calibration",
    "fit_idm",
    "fit_platt",
    "format_passstop_counts",
    "mae",
    "pass_stop",
    "passstop_counts",
    "passstop_scores",
    "pit",
    "point_errors",
    "pooled_coverage",
    "reliability",
    "run_evaluation",
    "twae",
    "worst_coverage_deviation",
    "write_calibrated_models",
    "write_report",
]
