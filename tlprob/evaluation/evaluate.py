"""The whole evaluation: the paper's ablation, the baselines, probabilistic scores, calibration and
pass/stop decisions, on the test split (validation for recalibration, training for fitted baselines).

:func:`run_evaluation` returns an :class:`Evaluation` holding every table and the data of every
figure; :mod:`tlprob.evaluation.report` renders it as HTML.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from tlprob.data.events import yellow_onset_events
from tlprob.data.io import Corpus
from tlprob.data.summary import default_windows
from tlprob.data.windows import SCENARIOS, WindowSpec, windows_at
from tlprob.distributed import Runner
from tlprob.errors import DataError
from tlprob.evaluation.ablation import (
    ParticleMedian,
    ablation_tables,
    gather_evaluation_sets,
    gather_point_errors,
    submit_evaluation_sets,
    submit_point_errors,
)
from tlprob.evaluation.baselines import IDM, ConstantAcceleration, ConstantVelocity, IDMParams, fit_idm
from tlprob.evaluation.calibration import LogisticStopModel
from tlprob.evaluation.metrics import (
    auc,
    brier,
    central_interval_coverage,
    cluster_bootstrap_ci,
    crps,
    energy_score,
    expected_calibration_error,
    pit,
)
from tlprob.inference.calibration import (
    FLOORS,
    LEVELS,
    Calibration,
    Recalibrator,
    apply_platt,
    fit_platt,
    quantile_bounds,
)
from tlprob.inference.forecaster import Forecaster
from tlprob.inference.request import REQUEST_CHUNK, ForecastRequest, submit_requests
from tlprob.policy.features import VARIANTS
from tlprob.policy.ood import OOD_THRESHOLD

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvaluationConfig:
    """What to evaluate.

    Attributes:
        stride: evaluate every ``stride``-th grid origin of each trip (5 = one window per second).
        max_point_windows: at most this many windows per scenario for the point forecasts.
        prob_windows: windows per scenario for the particle forecasts of ``mdn_All`` (test, and as many to
            recalibrate on: from val, or from the calibration corpus's training split where one is given); a
            third of it for ``mdn_NoFV``.
        particles: particles per window.
        median_particles: particles of the MDN median point forecasts (``mdn_<variant>``).
        idm_windows: training windows the IDM is fitted on.
        passstop_horizon: forecast horizon of the pass/stop decision at yellow onset, s.
        max_tts: pass/stop is scored on yellow-onset events at most this many seconds from the line.
        seed: every subsample and draw.
        score_all: score every window and event of the corpus (all of it the test split), for a corpus
            the models did not train on. Nothing is fitted on it then: the IDM takes its default
            parameters (:class:`~tlprob.evaluation.baselines.IDMParams`), there is no recalibrated stage,
            and neither the logistic pass/stop model nor Platt scaling is fitted (their columns are NaN).
    """

    stride: int = 5
    max_point_windows: int | None = 3000
    prob_windows: int = 300
    particles: int = 200
    median_particles: int = 100
    idm_windows: int = 600
    passstop_horizon: float = 8.0
    max_tts: float = 6.0
    seed: int = 0
    score_all: bool = False

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields."""
        return asdict(self)


@dataclass
class Evaluation:
    """Everything measured (tables are DataFrames; ``figures`` holds the data behind every figure)."""

    config: EvaluationConfig
    counts: pd.DataFrame
    point_errors: pd.DataFrame
    tables: dict[str, pd.DataFrame]
    probabilistic: pd.DataFrame
    coverage: pd.DataFrame
    passstop: pd.DataFrame
    idm_params: dict
    figures: dict = field(default_factory=dict)
    examples: dict = field(default_factory=dict)


#: Windows per chunk of the particle forecasts, and events per chunk of the pass/stop forecasts.
PARTICLE_CHUNK = 40
#: The splits whose yellow-onset events are forecast: of the corpus (Platt is fitted on val without a
#: calibration corpus) and of the calibration corpus (fitted on train, scored on test).
PASSSTOP_SPLITS, CALIBRATION_PASSSTOP_SPLITS = ("val", "test"), ("train", "test")


def _particle_chunk(forecaster: Forecaster, request, horizon: float, particles: int, seed: int):
    """Raw particles ``d, v`` (B, P, F) of ``forecaster`` for ``request``."""
    fc = forecaster.forecast(request, horizon=horizon, n_particles=particles, seed=seed, calibrated=False)
    return fc.d, fc.v


def _window_chunks(idx: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    """``(lo, idx[lo : lo + PARTICLE_CHUNK])`` for each chunk of the windows ``idx``."""
    for lo in range(0, len(idx), PARTICLE_CHUNK):
        yield lo, idx[lo : lo + PARTICLE_CHUNK]


def _particle_chunks(es, idx: np.ndarray, config: EvaluationConfig) -> Iterator[tuple[int, np.ndarray, tuple]]:
    """``(lo, at, args)`` per chunk ``at`` of windows ``idx`` of ``es`` (:class:`EvaluationSet`), from
    :func:`_window_chunks`: ``args`` are the arguments after the forecaster of :func:`_particle_chunk` for
    windows ``at``, ``config.particles`` each with seed ``config.seed + lo``."""
    for lo, at in _window_chunks(idx):
        yield lo, at, (es.request.take(at), es.horizon, config.particles, config.seed + lo)


def _chunk_sizes(idx: np.ndarray) -> list[int]:
    """The number of windows in each of :func:`_particle_chunks`' chunks of windows ``idx``."""
    return [len(at) for _, at in _window_chunks(idx)]


def _particle_priority(es, fit: bool) -> int:
    """The Dask priority of a particle chunk of ``es`` (:class:`EvaluationSet`; higher runs first): a fit
    window's chunks before a scored one's, since the recalibration the scored windows wait for is fitted
    on them, and within each the longer horizons first, the costlier chunks, so that the last chunks to
    run are short ones and the workers finish together."""
    return (1000 if fit else 0) + es.truth_d.shape[1]


def _bounds_chunk(forecaster: Forecaster, request, horizon: float, particles: int, seed: int) -> tuple:
    """The per-window quantiles a :class:`Recalibrator` is fitted on, of ``d`` and of ``v`` of the raw
    particles of :func:`_particle_chunk`."""
    return tuple(quantile_bounds(x) for x in _particle_chunk(forecaster, request, horizon, particles, seed))


#: The horizon steps a :class:`Recalibrator` pools: the 5 s scenarios together, and GYR (15 s) alone.
RECALIBRATION_GROUPS = (tuple(s for s in SCENARIOS if s != "GYR"), ("GYR",))


def submit_particle_bounds(forecaster, sets: dict, picks: dict, config: EvaluationConfig, runner: Runner, what: str):
    """Submit the quantiles (:func:`_bounds_chunk`) of the raw particle forecasts of windows
    ``picks[scenario]`` of ``sets[scenario]`` (:class:`EvaluationSet`), chunked by :func:`_particle_chunks`;
    ``forecaster`` may be a shared handle. Returns {scenario: handles}, for :func:`fit_recalibrators`."""
    return {
        scenario: [
            runner.submit(
                _bounds_chunk,
                forecaster,
                *args,
                label=f"particle forecasts of {what} {scenario} windows {lo}+",
                priority=_particle_priority(sets[scenario], fit=True),
            )
            for lo, _, args in _particle_chunks(sets[scenario], idx, config)
        ]
        for scenario, idx in picks.items()
    }


def fit_recalibrators(handles: dict, sets: dict, picks: dict, runner: Runner, desc: str) -> dict:
    """The :class:`Recalibrator` of ``d`` and of ``v`` {group: {"d", "v"}} of each of
    :data:`RECALIBRATION_GROUPS` with windows, fitted on the particle quantiles ``handles`` (from
    :func:`submit_particle_bounds`) of windows ``picks[scenario]`` of ``sets[scenario]``."""
    keys = [(g, s) for g in RECALIBRATION_GROUPS for s in g if s in handles]
    flat = [h for _, s in keys for h in handles[s]]
    sizes = [n for _, s in keys for n in _chunk_sizes(picks[s])]
    bounds = iter(runner.gather(flat, desc, sizes, "window"))
    runner.release(flat)
    per_group: dict = {}
    for group, s in keys:
        chunks = [next(bounds) for _ in handles[s]]
        idx = picks[s]
        per_group.setdefault(group, []).append((chunks, sets[s].truth_d[idx], sets[s].truth_v[idx]))
    return {
        group: {
            var: Recalibrator.fit_bounds(
                tuple(np.concatenate([c[k][j] for chunks, _, _ in parts for c in chunks], axis=-2) for j in range(3)),
                np.concatenate([p[1 + k] for p in parts]),
                floor=FLOORS[var],
            )
            for k, var in enumerate(("d", "v"))
        }
        for group, parts in per_group.items()
    }


def _score_chunk(
    forecaster: Forecaster,
    request,
    horizon: float,
    particles: int,
    seed: int,
    truth_d,
    truth_v,
    recal: dict | None,
    calibration: Calibration | None = None,
) -> dict:
    """Scores per window of the raw particles of :func:`_particle_chunk` (its arguments first) against
    ``truth_d``, ``truth_v`` (B, F): {stage: :func:`_prob_scores`}. Stages: ``raw``;
    given ``recal`` (per variable a :class:`Recalibrator` fitted by the evaluation), ``recalibrated``,
    rescaled by it; and, given the models' own ``calibration``, ``calibrated``, what the forecaster
    returns by default (:meth:`Calibration.apply`). The ``cover_<var>_<level>`` of the two recalibrated
    stages are the hits of their intervals with the conformal margins."""
    d, v = _particle_chunk(forecaster, request, horizon, particles, seed)
    truth = {"d": truth_d, "v": truth_v}
    out = {"raw": _prob_scores(d, v, truth)}
    if recal is not None:
        out["recalibrated"] = _prob_scores(recal["d"].apply(d), recal["v"].apply(v), truth)
        for var, raw in (("d", d), ("v", v)):
            for level in LEVELS:
                lo, hi = recal[var].interval(raw, level)
                out["recalibrated"][f"cover_{var}_{level}"] = (truth[var] >= lo) & (truth[var] <= hi)
    if calibration is not None:
        fc = _particles(*calibration.apply(d, v))
        fc.margins = calibration.margins(d.shape[-1])
        out["calibrated"] = _prob_scores(fc.d, fc.v, truth)
        for var in ("d", "v"):
            for level in LEVELS:
                bounds = fc.interval(level, var)
                out["calibrated"][f"cover_{var}_{level}"] = (truth[var] >= bounds[..., 0]) & (
                    truth[var] <= bounds[..., 1]
                )
    return out


def _particles(d: np.ndarray, v: np.ndarray):
    """A :class:`~tlprob.inference.forecast.Forecast` of the particles ``d``, ``v`` (B, P, F) alone, for
    its densities and intervals."""
    from tlprob.inference.forecast import Forecast

    return Forecast(
        times=np.arange(1, d.shape[-1] + 1) * 0.2,
        d=d,
        v=v,
        a=np.zeros_like(d),
        d0=d[:, 0, 0],
        v0=v[:, 0, 0],
        tl_phase=np.zeros(d.shape[::2], np.int8),
        signal_status=np.array([]),
    )


def _prob_scores(d, v, truth: dict) -> dict:
    """NLL, CRPS, energy score, PIT and central-interval hits per window and step (B, F) of the particles
    ``d``, ``v`` (B, P, F) against ``truth`` {"d", "v"} (B, F)."""
    out = {}
    fc = _particles(d, v)
    for var in ("d", "v"):
        x = d if var == "d" else v
        out[f"nll_{var}"] = -fc.log_density(var, truth[var])  # (B, F)
        out[f"crps_{var}"] = crps(x, truth[var])
        out[f"es_{var}"] = energy_score(x, truth[var])
        out[f"pit_{var}"] = pit(x, truth[var])
        for level, hit in central_interval_coverage(x, truth[var], LEVELS).items():
            out[f"cover_{var}_{level}"] = hit
    return out


def run_evaluation(
    corpus: Corpus,
    models_dir=None,
    config: EvaluationConfig = EvaluationConfig(),
    progress: bool = True,
    calibration: Corpus | None = None,
    runner: Runner | None = None,
) -> Evaluation:
    """Evaluate the models in ``models_dir`` (default: the shipped ones) on ``corpus``.

    Recalibration (interval spread and margins, Platt scaling of P(stop)) is fitted on ``corpus``'s
    validation split, or, given an independent ``calibration`` corpus (e.g. ``tlprob simulate --runs 192
    --seed 7``: splits are by run, so the validation split of the 24-run default corpus is only a few runs),
    on that corpus's training split; its test split is then scored too (``split == "calibration test"``
    in the coverage, probabilistic and pass/stop tables).

    The work runs in chunks on ``runner`` (default: serially in this process; see :mod:`tlprob.distributed`):
    the tracked histories :data:`~tlprob.inference.request.REQUEST_CHUNK` windows at a time, the point
    forecasts :data:`~tlprob.evaluation.ablation.POINT_CHUNK` per model, the particle forecasts and their
    scores and the pass/stop forecasts :data:`PARTICLE_CHUNK` at a time, each chunk with its own seed, so
    the tables do not depend on where or in which order chunks run.

    ``progress`` shows a bar over the six stages and, inside them, a bar of the windows (events) done,
    advanced as chunks complete (the runner's own ``progress`` where one is given).
    """
    runner = runner or Runner(progress=progress)
    rng = np.random.default_rng(config.seed)
    bar = tqdm(total=6, desc="evaluating", unit="stage", disable=not progress)
    short, long = default_windows(corpus)
    if config.score_all:
        for windows in (short, long):
            windows.meta["split"] = "test"
    sets = lambda tracks, short_w, long_w, split, n, seed: submit_evaluation_sets(
        tracks, short_w, long_w, split, config.stride, n, seed, runner=runner
    )
    pending = {
        "test": sets(corpus.tracks, short, long, "test", config.max_point_windows, config.seed),
        "train": sets(corpus.tracks, short, long, "train", config.idm_windows // 5, config.seed + 2),
    }
    if calibration is None:  # the validation windows are what the recalibration is fitted on
        pending["val"] = sets(corpus.tracks, short, long, "val", config.prob_windows, config.seed + 1)
    # the pass/stop forecasts (stage 5) need nothing of stages 1-4: submitted at a low priority, they fill
    # the time the workers would wait while this process builds windows, fits and assembles tables
    passstop_models = Forecaster(models_dir)
    own_events = _submit_events(corpus, short, passstop_models, config, PASSSTOP_SPLITS, runner, priority=-1)

    # 1. evaluation windows (causal histories) of the test split
    test = gather_evaluation_sets(pending["test"], runner, "tracking test histories")
    if not test:
        raise DataError(
            "too_short",
            f"nothing to score: the test split holds no forecast window (of {corpus.tracks['trip_id'].nunique()} "
            "trips; splits keep each run's and each vehicle's trips together, or each vehicle's where runs are "
            "few); score every window with the models as they are (tlprob evaluate --score-all)",
            source="corpus",
        )
    # the point forecasts of stage 3 but the IDM's (fitted in stage 2) submitted at once: the workers forecast
    # while this process scores the windows' novelty, windows the calibration corpus and fits the IDM
    models = {v: Forecaster(models_dir, variant=v) for v in VARIANTS}
    models |= {f"mdn_{v}": ParticleMedian(models[v], config.median_particles, config.seed) for v in VARIANTS}
    models |= {"CV": ConstantVelocity(), "CA": ConstantAcceleration()}
    point = submit_point_errors(models, test, runner)
    scorer = Forecaster(models_dir)
    ood = {s: scorer.ood_score(e.request) for s, e in test.items()}
    counts = pd.DataFrame(
        {
            "test windows": {s: len(e.index) for s, e in test.items()},
            "out of distribution": {s: 0 if x is None else int((x >= OOD_THRESHOLD).sum()) for s, x in ood.items()},
        }
    )
    calibration_events = None
    if calibration is not None:  # windowed while the workers forecast
        cal_short, cal_long = default_windows(calibration)
        pending |= {
            "calibration train": sets(
                calibration.tracks, cal_short, cal_long, "train", config.prob_windows, config.seed + 3
            ),
            "calibration test": sets(
                calibration.tracks, cal_short, cal_long, "test", config.prob_windows, config.seed + 4
            ),
        }
        calibration_events = _submit_events(
            calibration, cal_short, passstop_models, config, CALIBRATION_PASSSTOP_SPLITS, runner, priority=-1
        )
    passstop = (own_events, calibration_events, passstop_models.calibration)
    bar.update()

    # 2. the IDM fitted on training windows (all scenarios, 5 s)
    train = gather_evaluation_sets(pending["train"], runner, "tracking train histories")
    fit_set = [e for s, e in train.items() if s != "GYR"]
    if fit_set:
        fit_request = ForecastRequest.concat([e.request for e in fit_set])
        idm_params = fit_idm(fit_request, np.concatenate([e.truth_d for e in fit_set]), horizon=5.0)
    else:  # nothing to fit on (score_all)
        idm_params = IDMParams()
    models["IDM"] = IDM(idm_params)
    point |= submit_point_errors({"IDM": models["IDM"]}, test, runner)
    bar.update()

    # 3. point forecasts: the paper's four deterministic variants, the MDN medians and the baselines
    errors = gather_point_errors({(s, name): point[(s, name)] for s in test for name in models}, runner)
    tables = ablation_tables(errors)
    bar.update()

    # 4. particle forecasts of the MDN models, recalibrated per horizon step (pooled over the 5 s scenarios,
    #    and GYR alone) on the fit sets, scored on the test split (and the calibration corpus's test split)
    if calibration is None:
        fit_sets, scored = gather_evaluation_sets(pending["val"], runner, "tracking val histories"), {"test": test}
    else:
        cal_sets = {
            k: gather_evaluation_sets(pending[k], runner, f"tracking {k} histories")
            for k in ("calibration train", "calibration test")
        }
        fit_sets, scored = (
            cal_sets["calibration train"],
            {"test": test, "calibration test": cal_sets["calibration test"]},
        )
    n_windows = {"All": config.prob_windows, "NoFV": max(1, config.prob_windows // 3)}  # per scenario and split
    splits = {"fit": fit_sets, **scored}
    picks = {
        (variant, split_name, scenario): np.sort(rng.choice(len(es.index), min(n, len(es.index)), replace=False))
        for variant, n in n_windows.items()
        for split_name, sets_ in splits.items()
        for scenario, es in sets_.items()
    }
    own = {}  # variant -> the calibration its forecaster applies by default (None: the models have none)
    shared = {}  # variant -> its forecaster's handle
    bounds = {}  # variant -> {scenario: the handles of its fit windows' particle quantiles}
    for variant in n_windows:
        local = Forecaster(models_dir, variant=variant)
        own[variant], shared[variant] = local.calibration, runner.share(local)
        at = {s: picks[(variant, "fit", s)] for s in fit_sets}
        bounds[variant] = submit_particle_bounds(shared[variant], fit_sets, at, config, runner, f"mdn_{variant}, fit")
    groups = [g for g in RECALIBRATION_GROUPS if any(s in sets_ for sets_ in scored.values() for s in g)]
    score_keys = [
        (variant, group, split_name, s)
        for variant in n_windows
        for group in groups
        for split_name, sets_ in scored.items()
        for s in group
        if s in sets_
    ]
    # each variant's scored windows are forecast and scored in one chunk once its recalibration is fitted;
    # meanwhile the workers forecast the next variant's fit windows
    score_handles = {}
    for variant in n_windows:
        recal = fit_recalibrators(
            bounds[variant],
            fit_sets,
            {s: picks[(variant, "fit", s)] for s in fit_sets},
            runner,
            f"particle forecasts of mdn_{variant} to recalibrate on",
        )
        for key in (k for k in score_keys if k[0] == variant):
            _, group, split_name, scenario = key
            es, idx = scored[split_name][scenario], picks[(variant, split_name, scenario)]
            score_handles[key] = [
                runner.submit(
                    _score_chunk,
                    shared[variant],
                    *args,
                    es.truth_d[at],
                    es.truth_v[at],
                    recal.get(group),
                    own[variant],
                    label=f"particle forecasts and scores of mdn_{variant}, {split_name} {scenario} windows {lo}+",
                    priority=_particle_priority(es, fit=False),
                )
                for lo, at, args in _particle_chunks(es, idx, config)
            ]
    flat = [h for hs in score_handles.values() for h in hs]
    sizes = [n for (v, _, sp, s) in score_keys for n in _chunk_sizes(picks[(v, sp, s)])]
    scores = iter(runner.gather(flat, "particle forecasts, scores", sizes, "window"))
    runner.release(flat)
    prob_rows, cover_rows, pit_store = [], [], {}
    for variant, group, split_name, scenario in score_keys:
        chunks = [next(scores) for _ in score_handles[(variant, group, split_name, scenario)]]
        idx = picks[(variant, split_name, scenario)]
        for stage in chunks[0]:
            sc = {k: np.concatenate([c[stage][k] for c in chunks]) for k in chunks[0][stage]}
            prob_rows.append(
                {
                    "model": f"mdn_{variant}",
                    "split": split_name,
                    "scenario": scenario,
                    "stage": stage,
                    "windows": len(idx),
                    **{k: float(np.mean(sc[k])) for k in ("nll_d", "nll_v", "crps_d", "crps_v", "es_d", "es_v")},
                }
            )
            for var in ("d", "v"):
                if split_name == "test":
                    pit_store[(variant, scenario, stage, var)] = sc[f"pit_{var}"]
                for level in LEVELS:
                    hit = sc[f"cover_{var}_{level}"]
                    cover_rows.append(
                        pd.DataFrame(
                            {
                                "model": f"mdn_{variant}",
                                "split": split_name,
                                "scenario": scenario,
                                "stage": stage,
                                "variable": var,
                                "level": level,
                                "step": np.arange(1, hit.shape[1] + 1),
                                "hits": hit.sum(0),
                                "n": len(hit),
                            }
                        )
                    )
    probabilistic = pd.DataFrame(prob_rows)
    coverage = pd.concat(cover_rows, ignore_index=True)
    coverage["coverage"] = coverage["hits"] / coverage["n"]
    bar.update()

    # 5. pass/stop at yellow onset: the MDN forecast against the logistic dilemma-zone model
    passstop = finish_pass_stop(passstop, runner)
    bar.update()

    # 6. examples for the report (the paper's Fig. 6: RG, YR, GYR) and figure data
    examples = {}
    for scenario in ("RG", "YR", "GYR"):
        if scenario in test:
            es = test[scenario]
            adn = errors[
                (errors.scenario == scenario)
                & (errors.model == "All")
                & (errors.variable == "position")
                & (errors.metric == "ADN")
            ]
            k = int(np.argsort(adn["value"].to_numpy())[len(adn) // 2])  # the median case
            examples[scenario] = {
                "index": k,
                "truth_d": es.truth_d[k],
                "truth_v": es.truth_v[k],
                "horizon": es.horizon,
                "forecasts": {
                    name: model.most_probable(es.request.take(slice(k, k + 1)), horizon=es.horizon)
                    for name, model in models.items()
                    if name in ("All", "NoFV", "NoTL", "IDM")
                },
                "particles": Forecaster(models_dir).forecast(
                    es.request.take(slice(k, k + 1)), horizon=es.horizon, n_particles=500, seed=config.seed
                ),
            }
    bar.update()
    bar.close()
    figures = {"pit": {f"{a}/{b}/{c}/{d}": x for (a, b, c, d), x in pit_store.items()}}
    return Evaluation(
        config, counts, errors, tables, probabilistic, coverage, passstop, idm_params.to_dict(), figures, examples
    )


#: Why a yellow-onset event of the corpus is not scored (the keys of ``passstop.attrs["dropped"]``).
DROP_REASONS = {
    "beyond_max_tts": "farther than max_tts seconds from the line at onset (outside what is scored)",
    "undecided": "the record ends before the vehicle comes to rest or gets overshoot metres past the line",
    "short_history": "less than the 2 s history recorded before onset",
}


def _modes_chunk(
    forecaster: Forecaster,
    tracked,
    span: slice,
    signals,
    horizon: float,
    particles: int,
    seed: int,
    calibrated: bool = False,
) -> pd.DataFrame:
    """:meth:`Forecast.modes` of ``forecaster``'s forecast (raw, or ``calibrated``) of the requests ``span`` of
    the tracked chunk ``tracked`` under the timeline ``signals``."""
    request = tracked.take(span)
    fc = forecaster.forecast(request, signals, horizon=horizon, n_particles=particles, seed=seed, calibrated=calibrated)
    return fc.modes()


def _submit_events(
    corpus: Corpus,
    short,
    forecaster: Forecaster,
    config: EvaluationConfig,
    forecast_splits,
    runner: Runner,
    priority: int = 0,
    max_events: int | None = None,
    calibrated: bool = False,
) -> tuple:
    """Submit the tracking and forecasts of :func:`event_probabilities` at ``priority``
    (:meth:`~tlprob.distributed.Runner.submit`); returns the events kept and dropped per split and the
    chunks' handles, for :func:`_event_table`. ``max_events``: forecast at most this many events per
    split (a random subset, seeded by ``config.seed``, in the events' order); ``calibrated``: the
    forecaster's calibrated forecasts instead of its raw ones."""
    events, _ = yellow_onset_events(corpus, with_undecided=True)
    split_of = short.meta.drop_duplicates("trip_id").set_index("trip_id")["split"]
    events = events.assign(split=events["trip_id"].map(split_of).to_numpy())
    spec = WindowSpec()
    scored, dropped = {}, {}  # per split: the events kept and their windows' meta
    for name in ("train", "val", "test"):
        ev = events[events.split == name].reset_index(drop=True)
        far = ev["tts"].to_numpy() > config.max_tts
        undecided = ~far & ~ev["decided"].to_numpy(bool)
        ev = ev[~far & ~undecided].reset_index(drop=True)
        windows, found = windows_at(short.grid, spec, ev["trip_id"].to_numpy(), ev["t_onset"].to_numpy(), 0)
        dropped[name] = {
            "beyond_max_tts": int(far.sum()),
            "undecided": int(undecided.sum()),
            "short_history": int((~found).sum()),
        }
        ev, meta = ev[found].reset_index(drop=True).drop(columns="decided"), windows.meta
        if max_events is not None and len(ev) > max_events:
            keep = np.sort(np.random.default_rng(config.seed).choice(len(ev), max_events, replace=False))
            ev, meta = ev.iloc[keep].reset_index(drop=True), meta.iloc[keep].reset_index(drop=True)
        scored[name] = (ev, meta)
    shared, signals = runner.share(forecaster), runner.share(corpus.signals)
    pending = {}  # per split forecast: its events' chunks' handles and sizes
    for name, (ev, meta) in scored.items():
        if name not in forecast_splits or ev.empty:
            continue
        tracked, _ = submit_requests(
            corpus.tracks,
            meta["trip_id"].to_numpy(),
            meta["t0"].to_numpy(),
            spec.grid,
            lookback=10.0,
            runner=runner,
            priority=priority,
        )
        handles, sizes = [], []
        for lo in range(0, len(ev), PARTICLE_CHUNK):
            chunk, at = divmod(lo, REQUEST_CHUNK)
            handles.append(
                runner.submit(
                    _modes_chunk,
                    shared,
                    tracked[chunk],
                    slice(at, at + PARTICLE_CHUNK),
                    signals,
                    config.passstop_horizon,
                    config.particles,
                    config.seed + lo,
                    calibrated,
                    label=f"pass/stop forecasts, {name} events {lo}+",
                    priority=priority,
                )
            )
            sizes.append(min(PARTICLE_CHUNK, len(ev) - lo))
        pending[name] = (handles, sizes, tracked)
    return scored, dropped, pending


def _event_table(submitted: tuple, runner: Runner) -> pd.DataFrame:
    """The table of :func:`event_probabilities` from what :func:`_submit_events` submitted."""
    scored, dropped, pending = submitted
    flat = [h for handles, _, _ in pending.values() for h in handles]
    modes = iter(
        runner.gather(flat, "pass/stop forecasts", [n for _, sizes, _ in pending.values() for n in sizes], "event")
    )
    runner.release(flat + [h for _, _, tracked in pending.values() for h in tracked])
    rows = []
    for name, (ev, _) in scored.items():
        if name not in pending:
            rows.append(
                ev.assign(
                    p_model=np.nan,
                    p_intent=np.nan,
                    p_decision=np.nan,
                    p_if_stop=np.nan,
                    p_if_go=np.nan,
                    decision_applied=False,
                )
            )
            continue
        m = pd.concat([next(modes) for _ in pending[name][0]], ignore_index=True)
        rows.append(
            ev.assign(
                p_model=m["p_stop_bound"].to_numpy(),
                p_intent=m["p_stop_intent"].to_numpy(),
                p_decision=m["p_stop_decision"].to_numpy(),
                p_if_stop=m["p_stop_bound_if_stop"].to_numpy(),
                p_if_go=m["p_stop_bound_if_go"].to_numpy(),
                decision_applied=m["decision_applied"].to_numpy(bool),
            )
        )
    table = pd.concat(rows, ignore_index=True)
    table.attrs["dropped"] = dropped
    return table


def event_probabilities(
    corpus: Corpus,
    short,
    forecaster: Forecaster,
    config: EvaluationConfig,
    forecast_splits,
    runner: Runner | None = None,
    calibrated: bool = False,
) -> pd.DataFrame:
    """The yellow-onset events of ``corpus`` within ``max_tts`` of the line, one row each with ``split,
    tts, v, stop`` (observed) and ``p_model``, P(stop) of the MDN forecast (NaN outside ``forecast_splits``):
    the raw forecast, or with ``calibrated`` the forecaster's calibrated one (its intents drawn from the
    Platt-scaled decision prior), as :meth:`~tlprob.inference.forecaster.Forecaster.forecast` gives it.

    The forecast starts at the first grid time at or after onset, from the causal history (the tracker on
    the measurements up to then), with the signal over ``passstop_horizon`` seconds read from the corpus's
    timeline; P(stop) is the share of particles that have not passed the line by then
    (:meth:`tlprob.inference.forecast.Forecast.stop_bound`; any driver within ``max_tts`` of the line who
    goes has passed it by then), with the particles' intents drawn from the forecaster's decision model;
    ``p_intent`` is the share of particles that intend to stop and ``p_decision`` the P(stop) their intents
    were drawn from (NaN where no intent was drawn), and
    ``p_if_stop``/``p_if_go`` the stop-bound shares of the particles of either intent. Only the
    history needs to be recorded: an event's outcome is known once the vehicle has stopped or passed,
    however soon its record ends after that. The events left out are counted per split and reason
    (:data:`DROP_REASONS`) in ``attrs["dropped"]``. The histories are tracked in chunks
    (:func:`~tlprob.inference.request.submit_requests`) and the events forecast :data:`PARTICLE_CHUNK` at a
    time (seed ``config.seed`` plus the chunk's first event), each from its tracked chunk, on ``runner``
    (default: serially, no progress bar).
    """
    runner = runner or Runner(progress=False)
    submitted = _submit_events(corpus, short, forecaster, config, forecast_splits, runner, calibrated=calibrated)
    return _event_table(submitted, runner)


def pass_stop(
    corpus: Corpus,
    short,
    models_dir,
    config: EvaluationConfig,
    calibration: Corpus | None = None,
    calibration_short=None,
    runner: Runner | None = None,
) -> pd.DataFrame:
    """P(stop) at the yellow-onset events (:func:`event_probabilities`) of ``corpus`` (validation and
    test splits; ``split`` as in the corpus) and, given a ``calibration`` corpus, of its training and test
    splits (``split`` ``calibration train`` / ``calibration test``), with ``p_logistic`` from the logistic
    model and ``p_model_recalibrated`` (Platt scaling). Both maps are fitted on every event the fits may
    use: the logistic on the training splits, Platt on the calibration corpus's training split or, without
    one, on the corpus's validation split. Where those events cannot support a Platt fit
    (:func:`~tlprob.evaluation.calibration.fit_platt` refuses too few events or a single outcome),
    ``p_model_recalibrated`` is NaN and ``attrs["platt_refused"]`` says why.

    ``short``, ``calibration_short``: the 5 s windows of the two corpora (:func:`tlprob.data.default_windows`),
    which assign the splits; ``runner``: where the forecasts run (:func:`event_probabilities`).
    """
    runner = runner or Runner(progress=False)
    forecaster = Forecaster(models_dir)
    own = _submit_events(corpus, short, forecaster, config, PASSSTOP_SPLITS, runner)
    cal = (
        None
        if calibration is None
        else _submit_events(calibration, calibration_short, forecaster, config, CALIBRATION_PASSSTOP_SPLITS, runner)
    )
    return finish_pass_stop((own, cal, forecaster.calibration), runner)


def finish_pass_stop(submitted: tuple, runner: Runner | None = None) -> pd.DataFrame:
    """The table of :func:`pass_stop` from what was submitted: ``(own, calibration, models_calibration)``,
    the :func:`_submit_events` of the corpus and of the calibration corpus (None: none) and the models'
    own calibration."""
    runner = runner or Runner(progress=False)
    own, calibration, models_calibration = submitted
    table = _event_table(own, runner)
    dropped = dict(table.attrs["dropped"])
    if calibration is not None:
        cal = _event_table(calibration, runner)
        dropped |= {f"calibration {name}": n for name, n in cal.attrs["dropped"].items()}
        cal = cal[cal.split != "val"]  # not forecast: neither fitted on nor scored
        table = pd.concat([table, cal.assign(split="calibration " + cal["split"])], ignore_index=True)
    fit_logistic = table[table.split.isin(["train", "calibration train"])]
    if fit_logistic.empty:  # nothing to fit on (score_all)
        logistic, table["p_logistic"] = None, np.nan
    else:
        logistic = LogisticStopModel.fit(
            fit_logistic["tts"].to_numpy(), fit_logistic["v"].to_numpy(), fit_logistic["stop"].to_numpy()
        )
        table["p_logistic"] = logistic.predict(table["tts"], table["v"])
    platt_split = "val" if calibration is None else "calibration train"
    fit_platt_on = table[table.split == platt_split]
    try:
        platt = fit_platt(
            fit_platt_on["p_model"].to_numpy(), fit_platt_on["stop"].to_numpy(), source=f"{platt_split} split"
        )
        refused = None
    except DataError as exc:
        platt, refused = None, str(exc)
        log.warning("pass/stop recalibration not fitted: %s", refused)
    recalibrated = np.nan if platt is None else apply_platt(table["p_model"].fillna(0.5).to_numpy(), platt)
    table["p_model_recalibrated"] = np.where(table["p_model"].isna(), np.nan, recalibrated)
    if models_calibration is None:
        table["p_model_calibrated"] = np.nan
    else:  # as the forecaster applies it: to the drawn intents' prior, each intent's particles as they end
        p = table["p_model"].to_numpy(float)
        shifted = models_calibration.stop_bound(table["p_decision"], table["p_if_stop"], table["p_if_go"])
        calibrated = np.where(table["decision_applied"].to_numpy(bool), shifted, p)
        table["p_model_calibrated"] = np.where(np.isfinite(p), calibrated, np.nan)
    table.attrs |= {
        "logistic_weights": None if logistic is None else logistic.w.tolist(),
        "platt": platt,
        "platt_split": platt_split,
        "platt_refused": refused,
        "dropped": dropped,
    }
    return table


def passstop_counts(table: pd.DataFrame, split: str = "test") -> dict:
    """What the pass/stop scores of ``split`` rest on: events scored, of them stops and passes, events
    dropped per reason (:data:`DROP_REASONS`), and the Platt fit's events or why it was refused."""
    t = table[table.split == split]
    stops = int(t["stop"].sum())
    fit = table[table.split == table.attrs.get("platt_split")]
    return {
        "scored": len(t),
        "stops": stops,
        "passes": len(t) - stops,
        "dropped": table.attrs.get("dropped", {}).get(split, {}),
        "platt_fitted_on": {
            "split": table.attrs.get("platt_split"),
            "events": len(fit),
            "stops": int(fit["stop"].sum()),
        },
        "platt_refused": table.attrs.get("platt_refused"),
    }


def format_passstop_counts(counts: dict) -> str:
    """:func:`passstop_counts` as two lines of text."""
    dropped = ", ".join(f"{n} {reason.replace('_', ' ')}" for reason, n in counts["dropped"].items()) or "none"
    fit = counts["platt_fitted_on"]
    platt = (
        f"Platt scaling refused: {counts['platt_refused']}"
        if counts["platt_refused"]
        else f"Platt scaling fitted on {fit['events']} events ({fit['stops']} stops) of the {fit['split']} split"
    )
    return (
        f"{counts['scored']} events scored ({counts['stops']} stops, {counts['passes']} passes); dropped: {dropped}\n"
        f"{platt}"
    )


#: The P(stop) columns of the pass/stop table and their labels in the scores.
PASSSTOP_COLUMNS = {
    "p_intent": "MDN forecast, stop intents",
    "p_model": "MDN forecast",
    "p_model_calibrated": "MDN forecast, calibrated (the models' own)",
    "p_model_recalibrated": "MDN forecast, recalibrated",
    "p_logistic": "logistic (tts, v)",
}


def passstop_scores(table: pd.DataFrame, split: str = "test") -> pd.DataFrame:
    """Brier, ECE, AUC of each P(stop) column on ``split`` (``test``, or ``calibration test``), with the
    events scored and how many of them stopped, and each column's Brier minus the logistic model's on
    the same events with a 95 % interval from resampling whole simulation runs
    (:func:`cluster_bootstrap_ci`). A column without values (``p_model_recalibrated`` where Platt
    scaling was refused) scores NaN on 0 events."""
    t = table[table.split == split]
    y = t["stop"].to_numpy().astype(float)
    base = (t["p_logistic"].to_numpy() - y) ** 2
    rows = {}
    for col, label in PASSSTOP_COLUMNS.items():
        p = t[col].to_numpy(float)
        ok = np.isfinite(p)
        paired = ok & np.isfinite(base)  # the logistic's too (none without training events)
        diff = ((p - y) ** 2 - base)[paired]
        if not ok.any():
            rows[label] = {"events": 0, "stops": 0} | dict.fromkeys(
                ("brier", "ece", "auc", "brier_minus_logistic", "ci95_lo", "ci95_hi"), np.nan
            )
            continue
        lo, hi = cluster_bootstrap_ci(diff, t["run_id"].to_numpy()[paired]) if paired.any() else (np.nan, np.nan)
        rows[label] = {
            "events": int(ok.sum()),
            "stops": int(y[ok].sum()),
            "brier": brier(p[ok], y[ok]),
            "ece": expected_calibration_error(p[ok], y[ok]),
            "auc": auc(p[ok], y[ok]),
            "brier_minus_logistic": float(diff.mean()) if paired.any() else np.nan,
            "ci95_lo": lo,
            "ci95_hi": hi,
        }
    return pd.DataFrame(rows).T


def pooled_coverage(coverage: pd.DataFrame, model: str = "mdn_All", split: str = "test") -> pd.DataFrame:
    """Coverage per horizon step on ``split`` pooled over the 5 s scenarios (``5 s``) and for GYR
    (``15 s``): rows (horizon, stage, variable, level), columns steps."""
    c = coverage[(coverage.model == model) & (coverage.split == split)]
    c = c.assign(horizon=np.where(c["scenario"] == "GYR", "15 s", "5 s"))
    g = c.groupby(["horizon", "stage", "variable", "level", "step"])[["hits", "n"]].sum()
    return (g["hits"] / g["n"]).unstack("step")


def worst_coverage_deviation(coverage: pd.DataFrame, model: str = "mdn_All", split: str = "test") -> pd.DataFrame:
    """The largest ``|coverage - nominal|`` over horizon steps of :func:`pooled_coverage`: rows
    (horizon, stage, variable), columns levels."""
    pooled = pooled_coverage(coverage, model, split)
    return pooled.sub(pooled.index.get_level_values("level"), axis=0).abs().max(axis=1).unstack("level")


def ood_warning(ev: Evaluation) -> str | None:
    """One line on the test windows whose inputs lie out of the policies' training distribution
    (:data:`~tlprob.policy.ood.OOD_THRESHOLD`), or None where there are none."""
    flagged, total = int(ev.counts["out of distribution"].sum()), int(ev.counts["test windows"].sum())
    if not flagged:
        return None
    return (
        f"warning: {flagged} of {total} test windows ({100 * flagged / total:.1f} %) have inputs out of the "
        f"policies' training distribution (OOD score >= {OOD_THRESHOLD}); their forecasts deserve less trust"
    )


def evaluated_splits(ev: Evaluation) -> list[str]:
    """The splits an evaluation scored: ``test``, and ``calibration test`` when it had a calibration corpus."""
    return [s for s in ("test", "calibration test") if (ev.coverage["split"] == s).any()]
