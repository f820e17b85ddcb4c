"""Fit the calibration a forecaster applies (``tlprob calibrate``), on a corpus the policies did not train on.

For each MDN variant, particle forecasts of the corpus's windows (the causal histories of
:func:`~tlprob.evaluation.ablation.submit_evaluation_sets`, up to ``prob_windows`` per scenario) give
the spread factors and conformal margins per horizon step (:func:`fit_recalibrators`: the 5 s scenarios
pooled for the first 5 s, GYR's 15 s windows beyond), and the forecasts of the corpus's yellow-onset events
give the Platt scaling of the decision model's P(stop), fitted on the share of stop intents of the events
where it drew them. The result, one :class:`~tlprob.inference.calibration.Calibration` per variant, is
written beside a copy of the models.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from tlprob import __version__
from tlprob.data.io import Corpus
from tlprob.data.summary import default_windows
from tlprob.distributed import Runner
from tlprob.errors import DataError
from tlprob.evaluation.ablation import gather_evaluation_sets, submit_evaluation_sets
from tlprob.evaluation.evaluate import (
    RECALIBRATION_GROUPS,
    EvaluationConfig,
    _event_table,
    _submit_events,
    fit_recalibrators,
    submit_particle_bounds,
)
from tlprob.inference.calibration import FILE_NAME, Calibration, Recalibrator, fit_platt
from tlprob.inference.forecaster import Forecaster
from tlprob.policy import default_models_dir
from tlprob.policy.features import VARIANTS, Variant

#: Yellow-onset events per split to fit Platt scaling on, per window per scenario: its two parameters need
#: a few hundred events where the decision model applies to be any better than none.
EVENTS_PER_WINDOW = 4

#: The splits of a corpus that :func:`fit_calibration` reads by default: all of them (the corpus is
#: one the policies did not train on).
ALL_SPLITS = ("train", "val", "test")


def fit_calibration(
    corpus: Corpus,
    models_dir=None,
    splits: tuple[str, ...] = ALL_SPLITS,
    config: EvaluationConfig = EvaluationConfig(),
    variants: tuple[str, ...] = VARIANTS,
    fv_variant: str = "NoFV",
    source: str = "",
    runner: Runner | None = None,
) -> dict[str, Calibration]:
    """The :class:`Calibration` of each of ``variants`` (HV policy, with ``fv_variant`` for the front
    vehicle) of the models in ``models_dir`` (default: the shipped ones), fitted on ``splits`` of
    ``corpus``: ``config.prob_windows`` windows per scenario and :data:`EVENTS_PER_WINDOW` times as many
    yellow-onset events (within ``config.max_tts`` s of the line) per split, ``config.particles``
    particles each. ``source`` names the corpus in
    ``fitted_on``. Runs in chunks on ``runner`` (default: serially, with progress bars).

    Raises:
        DataError: (``too_short``) the splits hold no forecast window.
    """
    runner = runner or Runner()
    splits = tuple(splits)
    short, long = default_windows(corpus)
    passstop = _submit_events(
        corpus,
        short,
        Forecaster(models_dir),
        config,
        splits,
        runner,
        priority=-1,
        max_events=EVENTS_PER_WINDOW * config.prob_windows,
    )
    pending = submit_evaluation_sets(
        corpus.tracks, short, long, splits, config.stride, config.prob_windows, config.seed, runner=runner
    )
    if not pending:
        raise DataError(
            "too_short",
            f"no forecast windows in the {'/'.join(splits)} split(s) to calibrate on",
            source=source or "corpus",
        )
    sets = gather_evaluation_sets(pending, runner, "tracking histories to calibrate on")
    picks = {s: np.arange(len(es.index)) for s, es in sets.items()}
    bounds = {
        variant: submit_particle_bounds(
            runner.share(Forecaster(models_dir, variant=variant, fv_variant=fv_variant)),
            sets,
            picks,
            config,
            runner,
            f"mdn_{variant}",
        )
        for variant in variants
    }
    events = _event_table(passstop, runner)
    # Platt scaling maps the intent prior: it is fitted on the prior the intents were drawn from, as the
    # forecaster applies it to the prior before the draw, so that the stop-bound probability of the
    # forecast it feeds (each intent's particles keeping their intent as they did) matches the observed stops
    fit_on = events[events["decision_applied"].to_numpy(bool) & events["p_decision"].notna().to_numpy()]
    try:
        platt = fit_platt(
            fit_on["p_decision"].to_numpy(),
            fit_on["stop"].to_numpy(),
            source or "corpus",
            fit_on["p_if_stop"].to_numpy(),
            fit_on["p_if_go"].to_numpy(),
        )
        refused = None
    except DataError as exc:
        platt, refused = None, str(exc)
    fitted_on = {
        "corpus": source,
        "splits": list(splits),
        "windows": {s: len(es.index) for s, es in sets.items()},
        "particles": config.particles,
        "seed": config.seed,
        "platt_events": len(fit_on),
        "platt_stops": int(fit_on["stop"].sum()),
        "platt_refused": refused,
        "tlprob": __version__,
    }
    out = {}
    for variant in variants:
        groups = fit_recalibrators(bounds[variant], sets, picks, runner, f"particle forecasts of mdn_{variant}")
        short_r, long_r = (groups.get(g) for g in RECALIBRATION_GROUPS)
        recal = {var: _spliced(short_r and short_r[var], long_r and long_r[var]) for var in ("d", "v")}
        out[variant] = Calibration(
            variant,
            fv_variant,
            short.grid.dt,
            recal["d"],
            recal["v"],
            platt if Variant(variant).reads_tl else None,  # the decision model reads the signal
            fitted_on,
        )
    return out


def _spliced(first: Recalibrator | None, then: Recalibrator | None) -> Recalibrator:
    """``first``'s steps, then ``then``'s beyond them (either alone where the other is None)."""
    if first is None or then is None:
        return first or then
    n = len(first.scale)
    if len(then.scale) <= n:
        return first
    return Recalibrator(
        np.concatenate([first.scale, then.scale[n:]]),
        {level: np.concatenate([first.margins[level], then.margins[level][n:]]) for level in first.margins},
        first.floor,
    )


def write_calibrated_models(calibrations: dict[str, Calibration], models_dir, out) -> Path:
    """Copy the models of ``models_dir`` (default: the shipped ones) into ``out``, without their own
    calibrations, and write ``calibrations`` beside them; returns ``out``. ``out`` may be ``models_dir``."""
    source, out = Path(models_dir or default_models_dir()), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if source.resolve() != out.resolve():
        stale = {FILE_NAME.format(variant=v) for v in VARIANTS}
        for path in sorted(source.iterdir()):
            if path.is_file() and path.name not in stale:
                shutil.copy2(path, out / path.name)
    for calibration in calibrations.values():
        calibration.save(out)
    return out
