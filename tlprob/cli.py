"""The ``tlprob`` command line. Every command is a thin layer over the Python API."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from tlprob.errors import ClusterError, DataError


class UsageError(Exception):
    """A request the command refuses (e.g. a trip that is not in the file): :func:`main` prints it on one
    line and exits with status 2."""


def _runner(args: argparse.Namespace):
    """The :func:`tlprob.distributed.runner` of ``--scheduler``, ``--workers`` and ``--quiet``."""
    from tlprob.distributed import runner

    return runner(args.scheduler, args.workers, progress=not args.quiet)


def _simulate(args: argparse.Namespace) -> int:
    from tlprob.data import summarize
    from tlprob.data.sumo import CorpusSpec, generate_corpus

    spec = CorpusSpec(seed=args.seed, n_runs=args.runs, duration=args.duration, n_sites=args.family)
    started = time.perf_counter()
    with _runner(args) as runner:
        corpus = generate_corpus(spec, runner)
    out = corpus.save(args.out, fmt=args.format)
    print(f"wrote {out} in {time.perf_counter() - started:.0f} s")
    print(summarize(corpus).to_text())
    return 0


def _corpus(args: argparse.Namespace) -> int:
    from tlprob.data import default_corpus, load_corpus
    from tlprob.data.summary import plot_dilemma, summarize

    corpus = load_corpus(args.path) if args.path else default_corpus()
    if args.validate:
        from tlprob.data.realism import PASS, validate_realism

        limit = args.speed_limit / 3.6 if args.speed_limit is not None else None
        report = validate_realism(corpus, speed_limit=limit)
        print(report.to_text())
        if not report.passed:
            missed = report.table.index[report.table["status"] != PASS]
            print(f"tlprob corpus: {len(missed)} field target(s) not met: {', '.join(missed)}", file=sys.stderr)
            return 1
        return 0
    summary = summarize(corpus)
    print(summary.to_text())
    if args.plot:
        print(f"wrote {plot_dilemma(summary, args.plot)}")
    if args.json:
        print(f"wrote {summary.save_json(args.json)}")
    return 0


def _import(args: argparse.Namespace) -> int:
    from tlprob.data.adapters import import_dataset
    from tlprob.data.summary import summarize

    corpus = import_dataset(args.format, args.src, view=args.view, progress=not args.quiet)
    counts = corpus.meta["import"]
    print(
        f"read {counts['rows_in']} rows of {counts['objects']} objects in {counts['recordings']} recordings; "
        f"made {counts['trips']} trips ({counts['rows_out']} rows)"
    )
    for key, value in counts.items():
        if key not in ("rows_in", "objects", "recordings", "trips", "rows_out"):
            print(f"  {key}: {value}")
    print(summarize(corpus).to_text())
    print(f"wrote {corpus.save(args.out)}")
    return 0


def _track(args: argparse.Namespace) -> int:
    from tlprob.data import default_corpus, load_corpus
    from tlprob.tracking import TrackerParams, estimate_params, track
    from tlprob.tracking.assess import nees_test, rmse_table

    corpus = load_corpus(args.path) if args.path else default_corpus()
    params = TrackerParams()
    if args.fit:
        print(f"fitting tracker noise on {min(args.fit_trips, corpus.tracks.trip_id.nunique())} trips ...")
        params = estimate_params(
            corpus.tracks, params, max_tracks=args.fit_trips, fit_measurement=not args.known_sensors
        )
        print(json.dumps(params.to_dict(), indent=2))
    tracked, report = track(corpus, params, progress=not args.quiet)
    print(report)
    if "d_true" in tracked.tracks:
        print(rmse_table(tracked.tracks).round(4).to_string())
        print(nees_test(tracked.tracks).round(3).to_string())
    if args.out:
        print(f"wrote {tracked.save(args.out)}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from tlprob.data import default_corpus, load_corpus
    from tlprob.inference.train import TrainConfig, fit_decision, fit_ood, resume_conflicts, train_all
    from tlprob.policy.networks import PolicyConfig
    from tlprob.tracking import track

    configs = [PolicyConfig.shipped(v, h) for h in args.heads for v in args.variants]
    settings = {"seed": args.seed, "max_train": args.max_train, "signal_weight": args.signal_weight}
    if args.epochs is not None:
        settings["epochs"] = args.epochs
    train = TrainConfig.fine_tuning(args.init, **settings) if args.init else TrainConfig(**settings)
    if args.resume and (conflicts := resume_conflicts(args.work, configs, train)):
        raise UsageError("; ".join(conflicts))
    corpus = load_corpus(args.corpus) if args.corpus else default_corpus()
    started = time.perf_counter()
    tracked, report = track(corpus, progress=not args.quiet)
    print(report)
    with _runner(args) as runner:
        results = train_all(tracked, args.out, configs, args.work, train, resume=args.resume, runner=runner)
        ood = fit_ood(corpus, args.out, windows=args.ood_windows, runner=runner)
    for r in results:
        print(
            f"{r['model']}: best validation loss {r['best_val_loss']:.4f} after {r['epochs']} epochs, "
            f"{r['seconds']:.0f} s"
        )
    fitted = fit_decision(tracked, args.out, init=args.init)
    print(
        f"decision model: {fitted['samples']} yellow-light samples of {fitted['events']} training events; "
        f"Brier {fitted.get('val_onset_brier', float('nan')):.4f} at {fitted.get('val_onset_events', 0)} "
        "validation onsets"
    )
    if "kept" in fitted:
        print(f"decision model: kept from {args.init} ({fitted['kept']})")
    print(f"out-of-distribution quantiles: {ood['windows']} training windows")
    if args.init:
        print(
            f"fine-tuned from {args.init}; the calibration does not carry over: fit one with "
            f"tlprob calibrate --models {args.out} on data these models did not train on"
        )
    print(
        f"trained {len(results)} models into {args.out} in {time.perf_counter() - started:.0f} s "
        "(wall, tracking included)"
    )
    return 0


def _forecast(args: argparse.Namespace) -> int:
    from tlprob.data import load_signals, load_tracks
    from tlprob.inference.forecaster import Forecaster
    from tlprob.policy.ood import OOD_THRESHOLD

    tracks, report = load_tracks(args.tracks)
    signals = load_signals(args.signals) if args.signals else None
    trip = args.trip if args.trip is not None else int(tracks["trip_id"].iloc[0])
    if trip not in set(tracks["trip_id"]):
        raise UsageError(f"trip {trip} is not in {args.tracks}")
    forecaster = Forecaster(models_dir=args.models, variant=args.variant, fallback=args.fallback)
    request = forecaster.request_from_tracks(tracks, signals, t0=args.t0, trip_id=trip)
    if args.deterministic:
        result = forecaster.most_probable(request, signals, horizon=args.horizon)
    else:
        result = forecaster.forecast(
            request,
            signals,
            horizon=args.horizon,
            n_particles=args.particles,
            seed=args.seed,
            calibrated=False if args.raw else None,
        )
    out = result.save(args.out)
    modes = result.modes().iloc[0]
    print(
        f"trip {trip} at t0={request.t0[0]:.1f} s: d={request.d_hist[0, -1]:.1f} m, v={request.v_hist[0, -1]:.1f} m/s, "
        f"signal {result.signal_status[0]}"
    )
    print(
        f"P(pass)={modes.p_pass:.3f} P(stop)={modes.p_stop:.3f} P(undecided)={modes.p_undecided:.3f} "
        f"red-light violations {modes.red_violation_rate:.3f}"
    )
    if not args.deterministic:
        fitted = result.meta.get("calibration", {})
        print(
            f"calibrated with the models' calibration (fitted on {fitted.get('corpus') or 'a corpus'})"
            if result.meta["calibrated"]
            else "raw particles: not calibrated"
        )
    if modes.out_of_distribution:
        print(
            f"warning: its inputs lie at the edge of or beyond the models' training data (OOD score "
            f"{modes.ood_score:.4f} >= {OOD_THRESHOLD}); treat the forecast with care"
        )
    print(f"wrote {out}")
    if args.plot:
        result.plot(0, args.plot, title=f"trip {trip}, {result.meta['model']}")
        print(f"wrote {args.plot}")
    return 0


def _forecast_batch(args: argparse.Namespace) -> int:
    from tlprob.data import load_signals, load_tracks
    from tlprob.data.io import atomic_write
    from tlprob.inference.batch import forecast_batch, read_origins, requests_frame
    from tlprob.inference.forecaster import Forecaster
    from tlprob.inference.request import requests_in_chunks

    signals = load_signals(args.signals) if args.signals else None
    forecaster = Forecaster(models_dir=args.models, variant=args.variant, fallback=args.fallback)
    requests = args.requests
    with _runner(args) as runner:
        if args.origins:
            tracks, _ = load_tracks(args.requests)
            trip_ids, t0 = read_origins(args.origins)
            request = requests_in_chunks(tracks, trip_ids, t0, runner=runner)
            requests = Path(args.out) / "requests.parquet"
            table = requests_frame(request)
            atomic_write(requests, lambda tmp: table.to_parquet(tmp, index=False))
            print(f"tracked {request.batch} histories into {requests}")
        result = forecast_batch(
            requests, args.out, forecaster, signals, args.horizon, args.particles, args.seed, args.quantiles, runner
        )
    if result.out_of_distribution:
        print(
            f"warning: {result.out_of_distribution} of {result.vehicles} vehicles have inputs at the edge of or "
            "beyond the models' training data (out_of_distribution in vehicles/)"
        )
    print(
        f"forecast {result.vehicles} vehicles x {args.particles} particles in {result.partitions} partitions, "
        f"{result.seconds:.0f} s ({result.vehicles / max(result.seconds, 1e-9):.0f} vehicles/s); wrote {result.out}"
    )
    return 0


def _evaluation(args: argparse.Namespace):
    from tlprob.data import default_corpus, load_corpus
    from tlprob.evaluation.evaluate import EvaluationConfig, run_evaluation

    corpus = load_corpus(args.corpus) if args.corpus else default_corpus()
    calibration = load_corpus(args.calibration_corpus) if args.calibration_corpus else None
    config = EvaluationConfig(
        max_point_windows=args.max_windows,
        prob_windows=args.prob_windows,
        particles=args.particles,
        median_particles=args.median_particles,
        seed=args.seed,
        score_all=args.score_all,
    )
    with _runner(args) as runner:
        return run_evaluation(corpus, args.models, config, not args.quiet, calibration, runner)


def _calibrate(args: argparse.Namespace) -> int:
    from tlprob.data import load_corpus
    from tlprob.evaluation.calibrate import fit_calibration, write_calibrated_models
    from tlprob.evaluation.evaluate import EvaluationConfig

    corpus = load_corpus(args.corpus)
    config = EvaluationConfig(prob_windows=args.prob_windows, particles=args.particles, seed=args.seed)
    started = time.perf_counter()
    with _runner(args) as runner:
        calibrations = fit_calibration(
            corpus, args.models, tuple(args.splits), config, tuple(args.variants), source=args.corpus, runner=runner
        )
    out = write_calibrated_models(calibrations, args.models, args.out)
    steps = {"1 s": 4, "5 s": 24, "15 s": 74}
    print("spread factors per horizon (d / v; >1 widens the raw particles' spread):")
    for variant, c in calibrations.items():
        factors = "  ".join(
            f"{name} {c.d.upto(k + 1).scale[k]:.2f}/{c.v.upto(k + 1).scale[k]:.2f}" for name, k in steps.items()
        )
        print(f"  mdn_{variant}: {factors}")
    fitted = next(iter(calibrations.values())).fitted_on
    windows = sum(fitted["windows"].values())
    platt = next((c.platt for c in calibrations.values() if c.platt is not None), None)
    print(
        f"fitted on {windows} windows of the {'/'.join(args.splits)} split(s) of {args.corpus}; "
        + (
            f"Platt scaling of P(stop) a={platt[0]:.3f}, b={platt[1]:.3f} on {fitted['platt_events']} events"
            if platt
            else f"no Platt scaling: {fitted['platt_refused']}"
        )
    )
    print(f"wrote calibrated models into {out} in {time.perf_counter() - started:.0f} s")
    return 0


def _print_evaluation(ev) -> None:
    from tlprob.evaluation.evaluate import (
        evaluated_splits,
        format_passstop_counts,
        ood_warning,
        passstop_counts,
        passstop_scores,
        worst_coverage_deviation,
    )

    if warning := ood_warning(ev):
        print(warning)
    for var, table in ev.tables.items():
        print(f"\n{var} errors (MAE, TWAE, ADN) per scenario and model:")
        print(table.round(3).to_string())
    print("\nprobabilistic scores:")
    print(ev.probabilistic.round(3).to_string(index=False))
    for split in evaluated_splits(ev):
        print(f"\nlargest |coverage - nominal| over horizon steps ({split}):")
        print(worst_coverage_deviation(ev.coverage, split=split).round(3).to_string())
        print(f"\npass/stop at yellow onset ({split}):")
        print(passstop_scores(ev.passstop, split).round(4).to_string())
        print(format_passstop_counts(passstop_counts(ev.passstop, split)))


def _write_tables(ev, out_dir: str | Path) -> Path:
    """Write the per-window errors, coverage and pass/stop tables (parquet) and the probabilistic scores (CSV)
    into ``out_dir``, each file atomically; returns the directory."""
    from tlprob.data.io import atomic_write

    out = Path(out_dir)
    for name in ("point_errors", "coverage", "passstop"):
        table = getattr(ev, name)
        atomic_write(out / f"{name}.parquet", lambda tmp: table.to_parquet(tmp, index=False))
    atomic_write(out / "probabilistic.csv", lambda tmp: ev.probabilistic.to_csv(tmp, index=False))
    return out


def _evaluate(args: argparse.Namespace) -> int:
    ev = _evaluation(args)
    _print_evaluation(ev)
    if args.out:
        print(f"wrote {_write_tables(ev, args.out)}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from tlprob.evaluation.report import write_report

    ev = _evaluation(args)
    _print_evaluation(ev)
    print(f"wrote {write_report(ev, args.out)}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from tlprob.data import default_corpus
    from tlprob.data.summary import plot_dilemma, summarize
    from tlprob.evaluation.report import write_report

    out = Path(args.out)
    summary = summarize(default_corpus())
    print(summary.to_text())
    print(f"wrote {plot_dilemma(summary, out / 'dilemma_zone.png')}")
    ev = _evaluation(args)
    _print_evaluation(ev)
    print(f"wrote {write_report(ev, out, title='tlprob demo: evaluation on the embedded corpus')}")
    return 0


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line ``tlprob: error: ...`` on stderr and exit status 2, as a
    DataError's are.

    ``options``: a function that adds the parser's arguments, called once, when the parser first parses
    or formats its help or usage (a subcommand's options import what they read their defaults from).
    """

    def __init__(self, *args, options=None, **kwargs):
        super().__init__(*args, **kwargs)
        self._options = options

    def _add_options(self) -> None:
        if self._options is not None:
            options, self._options = self._options, None
            options(self)

    def parse_known_args(self, args=None, namespace=None):
        self._add_options()
        return super().parse_known_args(args, namespace)

    def format_usage(self) -> str:
        self._add_options()
        return super().format_usage()

    def format_help(self) -> str:
        self._add_options()
        return super().format_help()

    def error(self, message: str):
        self.exit(2, f"tlprob: error: {message} (see {self.prog} --help)\n")


class _Version(argparse.Action):
    """``--version``: print ``tlprob <version>`` and exit; the installed distribution's version is read from
    its metadata only when asked, so that building the parser reads nothing."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        import tlprob

        print(f"tlprob {tlprob.__version__}")
        parser.exit()


def _checked(convert, text: str, rule: str, ok=lambda value: True):
    """``convert(text)`` where that succeeds and the value passes ``ok``; else an argparse error that the
    value must be ``rule``."""
    try:
        value = convert(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {rule}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"must be {rule}, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    return _checked(int, text, "an integer >= 1", lambda value: value >= 1)


def _seed(text: str) -> int:
    return _checked(int, text, "an integer in [0, 2**63)", lambda value: 0 <= value < 2**63)


def _particles(text: str) -> int:
    from tlprob.inference.forecaster import MAX_PARTICLES

    return _checked(int, text, f"an integer in [1, {MAX_PARTICLES}]", lambda value: 1 <= value <= MAX_PARTICLES)


def _positive_float(text: str) -> float:
    return _checked(float, text, "a finite number > 0", lambda value: math.isfinite(value) and value > 0)


def _probability(text: str) -> float:
    return _checked(float, text, "a number strictly between 0 and 1", lambda x: 0 < x < 1)


def _finite_float(text: str) -> float:
    return _checked(float, text, "a finite number", math.isfinite)


def _horizon(text: str) -> float:
    """A forecast horizon, s: what :meth:`TimeGrid.steps_for` of the default grid accepts."""
    from tlprob.config import DEFAULT_GRID as grid

    def convert(t: str) -> float:
        grid.steps_for(float(t))
        return float(t)

    return _checked(convert, text, f"a multiple of {grid.dt:g} s in [{grid.dt:g}, {grid.max_horizon_s:g}] s")


def _creatable(path: Path) -> None:
    """Refuse a path under which no file can be made: its nearest existing ancestor is not a directory, or
    refuses a new file (probed with an anonymous temporary file, which also catches read-only file
    systems and a root user's special folders)."""
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise argparse.ArgumentTypeError(f"{existing} is not a directory")
    try:
        tempfile.TemporaryFile(dir=existing).close()
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"cannot write in {existing}: {exc.strerror}") from None


def _output_dir(text: str) -> str:
    """A directory to write into: an existing one, or one that can be made."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} exists and is not a directory")
    _creatable(path)
    return text


def _output_file(text: str) -> str:
    """A file to write: not a directory, in a directory that exists or can be made."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a directory")
    _creatable(path.parent)
    return text


def _forecast_file(text: str) -> str:
    """A forecast file to write (:meth:`Forecast.save`): ``.nc`` or ``.parquet``."""
    from tlprob.inference.forecast import FILE_SUFFIXES

    if Path(text).suffix not in FILE_SUFFIXES:
        raise argparse.ArgumentTypeError(f"must end in {' or '.join(FILE_SUFFIXES)}, got {text!r}")
    return _output_file(text)


def _figure_file(text: str) -> str:
    """An image file to write, in a format matplotlib writes (:func:`tlprob.data.io.figure_format`)."""
    from tlprob.data.io import figure_format

    try:
        figure_format(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return _output_file(text)


def _default(function, name: str):
    """The default of ``function``'s parameter ``name``: where the CLI's default is the API's, it is read
    from there."""
    import inspect

    return inspect.signature(function).parameters[name].default


def _models_dir(text: str) -> str:
    """A models directory (a policy JSON in it), or ``shipped`` for the shipped models."""
    from tlprob.policy import default_models_dir

    if text == "shipped":
        return str(default_models_dir())
    path = Path(text)
    if not path.is_dir() or not any(path.glob("*_*.json")):
        raise argparse.ArgumentTypeError(f"{text!r} is not a models directory (no policy files in it)")
    return text


def _scheduler(text: str) -> str:
    from tlprob.distributed import check_scheduler

    try:
        return check_scheduler(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _parallel_options(p: argparse.ArgumentParser, what: str) -> None:
    """``--scheduler`` and ``--workers``: where the command's chunks (``what``) run (:mod:`tlprob.distributed`)."""
    from tlprob.distributed import DEFAULT_SCHEDULER, cores

    p.add_argument(
        "--scheduler",
        type=_scheduler,
        default=DEFAULT_SCHEDULER,
        help=f"where the {what} run: 'local' (a cluster of this machine's worker processes), 'none' "
        "(serially, in this process) or a Dask scheduler's address, tcp://host:8786 (default %(default)s)",
    )
    p.add_argument(
        "--workers",
        type=_positive_int,
        default=cores(),
        help="worker processes of the local cluster, one thread each (default: this machine's cores, %(default)s)",
    )


def _simulate_options(p: argparse.ArgumentParser) -> None:
    """The options of ``tlprob simulate``, with :class:`CorpusSpec`'s defaults; without SUMO (the ``sim``
    extra), exit 2 with one line saying how to install it."""
    from tlprob.data.sumo import SumoNotInstalled

    try:
        from tlprob.data.sumo import CorpusSpec
    except SumoNotInstalled as exc:
        p.exit(2, f"tlprob: error: {exc}\n")
    spec = CorpusSpec()
    p.add_argument("--out", required=True, type=_output_dir, help="corpus directory to write")
    p.add_argument(
        "--runs",
        type=_positive_int,
        default=spec.n_runs,
        help="simulation runs, spread over the day (default %(default)s)",
    )
    p.add_argument(
        "--duration",
        type=_positive_float,
        default=spec.duration,
        help="recorded departures per run, s (default %(default)g)",
    )
    p.add_argument(
        "--family",
        type=_positive_int,
        default=spec.n_sites,
        metavar="N",
        help="intersections drawn from the family (lanes, speed limit, signal timing, control, driver mix, "
        "demand, heavy vehicles), every two differing in at least two of lanes, speed limit, yellow, "
        "control and driver mix; run k simulates site k %% N (default %(default)s)",
    )
    p.add_argument(
        "--seed", type=_seed, default=spec.seed, help="root seed (default %(default)s: the embedded corpus's)"
    )
    _parallel_options(p, "SUMO runs")
    p.add_argument("--format", choices=("parquet", "csv"), default="parquet")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _corpus_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", nargs="?", help="corpus directory (default: the embedded corpus)")
    p.add_argument("--plot", type=_figure_file, help="write the dilemma-zone plot to this PNG")
    p.add_argument("--json", type=_output_file, help="write the summary as JSON")
    p.add_argument(
        "--validate",
        action="store_true",
        help="hold the corpus against the published field measurements of drivers at signals "
        "(tlprob.data.realism.FIELD_TARGETS) and print the table; exit 1 if a target is missed",
    )
    p.add_argument(
        "--speed-limit",
        type=float,
        metavar="KMH",
        help="the site's posted speed limit, km/h, for --validate (default: from the corpus's meta.json)",
    )


def _import_options(p: argparse.ArgumentParser) -> None:
    """The options of ``tlprob import``: formats from :data:`FORMATS`, DAIR views from :data:`VIEWS`."""
    from tlprob.data.adapters import FORMATS
    from tlprob.data.adapters.dair import VIEWS

    p.add_argument("format", choices=FORMATS, help="the dataset's format")
    p.add_argument("src", help="the dataset's folder (as released: e.g. V2X-Seq-TFD, or SinD's Data)")
    p.add_argument("--out", type=_output_dir, required=True, help="write the corpus here")
    p.add_argument(
        "--view",
        choices=sorted(VIEWS),
        default="infrastructure",
        help="dair-v2x-seq: whose trajectories (default %(default)s: the road-side sensors of the cooperative scenes)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _track_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", nargs="?", help="corpus directory (default: the embedded corpus)")
    p.add_argument(
        "--out", type=_output_dir, help="write the tracked corpus (tracks with *_est, *_filt, cov_filt_* columns) here"
    )
    p.add_argument("--fit", action="store_true", help="first fit the noise parameters to this corpus (max likelihood)")
    p.add_argument("--fit-trips", type=_positive_int, default=100, help="trips used by --fit (default 100)")
    p.add_argument(
        "--known-sensors", action="store_true", help="with --fit: keep the measurement sigmas, fit the process only"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _train_options(p: argparse.ArgumentParser) -> None:
    """The options of ``tlprob train``: variants from :data:`VARIANTS`, defaults from :class:`TrainConfig`
    and :func:`train_all`."""
    from tlprob.inference import TrainConfig
    from tlprob.inference.train import FINE_TUNE_LR, FINE_TUNE_PATIENCE, fit_ood
    from tlprob.policy import VARIANTS
    from tlprob.policy.networks import HEADS

    train = TrainConfig()
    p.add_argument("--corpus", help="corpus directory (default: the embedded corpus)")
    p.add_argument(
        "--init",
        type=_models_dir,
        help="fine-tune the policies and the decision model of this models directory ('shipped': the shipped "
        f"models) instead of training afresh: learning rate {FINE_TUNE_LR:g}, early stop after "
        f"{FINE_TUNE_PATIENCE} epochs without a better validation loss",
    )
    p.add_argument(
        "--out",
        type=_output_dir,
        default="runs/models",
        help="where the model files go (default runs/models; make models writes the shipped tlprob/assets/models)",
    )
    p.add_argument(
        "--work", type=_output_dir, default="runs/train", help="checkpoints and prepared sequences (default runs/train)"
    )
    p.add_argument(
        "--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS, help="context variants (default: all)"
    )
    p.add_argument("--heads", nargs="+", default=list(HEADS), choices=HEADS, help="policy heads (default: both)")
    p.add_argument("--epochs", type=_positive_int, help=f"at most this many epochs (default {train.epochs})")
    p.add_argument("--max-train", type=_positive_int, help="use at most this many training sequences")
    p.add_argument("--seed", type=_seed, default=train.seed, help="default %(default)s")
    p.add_argument(
        "--ood-windows",
        type=_positive_int,
        default=_default(fit_ood, "windows"),
        help="training windows the out-of-distribution quantiles are fitted on (default %(default)s)",
    )
    p.add_argument(
        "--signal-weight",
        type=_positive_float,
        help="loss weight of the steps at a yellow light or a red one under 5 s old, "
        "for the TL-aware variants (default: 6 for det, 1 for mdn)",
    )
    _parallel_options(p, "models trained (one thread each)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the checkpoints in --work (refused if they were made with other settings)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _forecaster_options(p: argparse.ArgumentParser) -> None:
    """``--variant``, ``--fallback`` and ``--models``: the :class:`Forecaster` of forecast and forecast-batch."""
    from tlprob.inference import FALLBACKS, Forecaster
    from tlprob.policy import VARIANTS

    p.add_argument(
        "--variant",
        default=_default(Forecaster, "variant"),
        choices=VARIANTS,
        help="context variant (default %(default)s)",
    )
    p.add_argument(
        "--fallback",
        default=_default(Forecaster, "fallback"),
        choices=FALLBACKS,
        help="when the signal timeline does not cover the horizon: sample the switch times from the signal's "
        "history, hold the phase, or refuse (default %(default)s)",
    )
    p.add_argument("--models", help="model directory (default: the shipped models)")


def _forecast_options(p: argparse.ArgumentParser) -> None:
    """The options of ``tlprob forecast``: choices from :data:`VARIANTS` and :data:`FALLBACKS`, defaults from
    :class:`Forecaster` and :meth:`Forecaster.forecast`."""
    from tlprob.config import DEFAULT_GRID
    from tlprob.inference import Forecaster

    p.add_argument("tracks", help="tracks table (canonical schema)")
    p.add_argument("--signals", help="signal timeline (SPaT) of the trip's run")
    p.add_argument("--trip", type=int, help="trip_id to forecast (default: the first)")
    p.add_argument(
        "--t0", type=_finite_float, help="forecast origin in the run's clock, s (default: the trip's last sample)"
    )
    p.add_argument(
        "--horizon",
        type=_horizon,
        default=_default(Forecaster.forecast, "horizon"),
        help=f"s, a multiple of {DEFAULT_GRID.dt:g} s up to {DEFAULT_GRID.max_horizon_s:g} s (default %(default)g)",
    )
    p.add_argument(
        "--particles", type=_particles, default=_default(Forecaster.forecast, "n_particles"), help="default %(default)s"
    )
    p.add_argument("--seed", type=_seed, default=_default(Forecaster.forecast, "seed"), help="default %(default)s")
    p.add_argument(
        "--deterministic", action="store_true", help="the most probable trajectory (f_d) instead of particles"
    )
    p.add_argument("--raw", action="store_true", help="the rollout's raw particles, without the models' calibration")
    _forecaster_options(p)
    p.add_argument("--out", required=True, type=_forecast_file, help="forecast file: .nc (netCDF) or .parquet")
    p.add_argument("--plot", type=_figure_file, help="fan chart PNG")


def _forecast_batch_options(p: argparse.ArgumentParser) -> None:
    """The options of ``tlprob forecast-batch``: defaults from :func:`forecast_batch` and :class:`Forecaster`."""
    from tlprob.config import DEFAULT_GRID
    from tlprob.inference.batch import forecast_batch

    p.add_argument(
        "requests",
        help="requests table (parquet file or directory; one row per vehicle, see the docs), or with --origins "
        "a canonical tracks table (CSV/parquet)",
    )
    p.add_argument("--out", required=True, type=_output_dir, help="output directory (vehicles/, quantiles/)")
    p.add_argument(
        "--origins",
        help="CSV/parquet of trip_id, t0: forecast these vehicles of the tracks table REQUESTS from these times",
    )
    p.add_argument("--signals", help="signal timeline (SPaT) that requests with run_id, signal_group, t0 read")
    p.add_argument(
        "--horizon",
        type=_horizon,
        default=_default(forecast_batch, "horizon"),
        help=f"s, a multiple of {DEFAULT_GRID.dt:g} s up to {DEFAULT_GRID.max_horizon_s:g} s (default %(default)g)",
    )
    p.add_argument(
        "--particles", type=_particles, default=_default(forecast_batch, "particles"), help="default %(default)s"
    )
    p.add_argument("--seed", type=_seed, default=_default(forecast_batch, "seed"), help="default %(default)s")
    p.add_argument(
        "--quantiles",
        type=_probability,
        nargs="+",
        default=list(_default(forecast_batch, "quantiles")),
        help="quantile levels of d and v written per step (default %(default)s)",
    )
    _forecaster_options(p)
    _parallel_options(p, "partitions")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _evaluation_options(p: argparse.ArgumentParser, **overrides) -> None:
    """The options of evaluate, report and demo: defaults from :class:`~tlprob.evaluation.EvaluationConfig`,
    with ``overrides`` (field -> value) in their place."""
    from tlprob.evaluation import EvaluationConfig

    config = replace(EvaluationConfig(), **overrides)
    p.add_argument("--corpus", help="corpus directory (default: the embedded corpus)")
    p.add_argument("--models", help="model directory (default: the shipped models)")
    p.add_argument(
        "--max-windows",
        type=_positive_int,
        default=config.max_point_windows,
        help="point-forecast windows per scenario (default %(default)s)",
    )
    p.add_argument(
        "--prob-windows",
        type=_positive_int,
        default=config.prob_windows,
        help="particle-forecast windows per scenario (default %(default)s)",
    )
    p.add_argument(
        "--particles",
        type=_particles,
        default=config.particles,
        help="particles per probabilistic forecast (default %(default)s)",
    )
    p.add_argument(
        "--median-particles",
        type=_particles,
        default=config.median_particles,
        help="particles of the MDN median point forecasts, mdn_<variant> (default %(default)s)",
    )
    p.add_argument("--seed", type=_seed, default=config.seed, help="default %(default)s")
    p.add_argument(
        "--calibration-corpus",
        help="an independent corpus (tlprob simulate --runs 192 --seed 7) to fit the "
        "recalibration on (its training split) and to score on as well (its test split)",
    )
    p.add_argument(
        "--score-all",
        action="store_true",
        help="score every window and event of the corpus with the models as they are, fitting nothing on it "
        "(for a corpus they did not train on: no IDM fit, no recalibration, no logistic or Platt fit)",
    )
    _parallel_options(p, "evaluation chunks")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _calibrate_options(p: argparse.ArgumentParser) -> None:
    """The options of ``tlprob calibrate``: defaults from :class:`~tlprob.evaluation.EvaluationConfig` and
    :func:`~tlprob.evaluation.calibrate.fit_calibration`."""
    from tlprob.evaluation import EvaluationConfig
    from tlprob.evaluation.calibrate import ALL_SPLITS
    from tlprob.policy import VARIANTS

    config = EvaluationConfig()
    p.add_argument("--corpus", required=True, help="corpus directory the models were not trained on")
    p.add_argument("--models", help="model directory to calibrate (default: the shipped models)")
    p.add_argument(
        "--out", type=_output_dir, required=True, help="where the models go, with their calibration (may be --models)"
    )
    p.add_argument(
        "--splits",
        nargs="+",
        default=list(ALL_SPLITS),
        choices=ALL_SPLITS,
        help="the corpus's splits to fit on (default: all of them)",
    )
    p.add_argument(
        "--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS, help="context variants (default: all)"
    )
    p.add_argument(
        "--prob-windows",
        type=_positive_int,
        default=config.prob_windows,
        help="windows per scenario to fit on (default %(default)s)",
    )
    p.add_argument(
        "--particles", type=_particles, default=config.particles, help="particles per window (default %(default)s)"
    )
    p.add_argument("--seed", type=_seed, default=config.seed, help="default %(default)s")
    _parallel_options(p, "calibration chunks")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _evaluate_options(p: argparse.ArgumentParser) -> None:
    _evaluation_options(p)
    p.add_argument("--out", type=_output_dir, help="write the per-window errors, coverage and pass/stop tables here")


def _report_options(p: argparse.ArgumentParser) -> None:
    _evaluation_options(p)
    p.add_argument("--out", type=_output_dir, default="out/report", help="output directory (default out/report)")


def _demo_options(p: argparse.ArgumentParser) -> None:
    _evaluation_options(p, max_point_windows=1000, median_particles=50)
    p.add_argument("--out", type=_output_dir, default="out/demo", help="output directory (default out/demo)")


#: The subcommands: name, help, the function that adds its options, its handler.
_COMMANDS = (
    (
        "simulate",
        "generate a SUMO corpus (tracks, signals, drivers, meta); needs pip install 'tlprob[sim]'",
        _simulate_options,
        _simulate,
    ),
    (
        "import",
        "read a public dataset with signal states (DAIR-V2X-Seq, SinD) into a canonical corpus",
        _import_options,
        _import,
    ),
    ("corpus", "summarise a corpus: windows per scenario and split, dilemma-zone table", _corpus_options, _corpus),
    ("track", "Kalman-filter and RTS-smooth every trip and lead track of a corpus", _track_options, _track),
    ("train", "train the policy models (variants x heads) by behaviour cloning", _train_options, _train),
    ("forecast", "forecast a trip from a canonical tracks file (CSV/parquet)", _forecast_options, _forecast),
    (
        "forecast-batch",
        "forecast every vehicle of a requests table (or of a tracks table at given origins) into partitioned parquet",
        _forecast_batch_options,
        _forecast_batch,
    ),
    (
        "calibrate",
        "fit the recalibration of the particle forecasts and of P(stop) on a corpus, written beside the models",
        _calibrate_options,
        _calibrate,
    ),
    (
        "evaluate",
        "the paper's ablation, baselines, calibration and pass/stop scores on the test split",
        _evaluate_options,
        _evaluate,
    ),
    ("report", "evaluate and write a self-contained HTML report and its JSON", _report_options, _report),
    ("demo", "the main job on the embedded corpus: summary, evaluation and report", _demo_options, _demo),
)


def build_parser() -> argparse.ArgumentParser:
    """The ``tlprob`` argument parser.

    One subcommand each for simulate, corpus, track, train, forecast, evaluate, report and demo; each sets
    ``func``, the handler that :func:`main` calls with the parsed namespace. A subcommand's options are
    added when it is parsed or its help shown (:class:`_Parser`): they read their choices and defaults
    from the modules that define them, and only that subcommand's modules are imported.
    """
    parser = _Parser(prog="tlprob", description=__doc__)
    parser.add_argument("--version", action=_Version, help="print the version (tlprob <version>) and exit")
    parser.add_argument("-v", "--verbose", action="store_true", help="log what loaders drop and why")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, help_text, options, handler in _COMMANDS:
        sub.add_parser(name, help=help_text, options=options).set_defaults(func=handler)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``tlprob`` command line.

    Args:
        argv: the arguments after the program name; None reads ``sys.argv[1:]``.

    Returns:
        The exit status: the subcommand's (0 on success), or 2 after printing one line to stderr for bad
        input data (:class:`DataError`), a refused request (:class:`UsageError`), a cluster that cannot
        be reached or lost a chunk (:class:`ClusterError`) or file-system trouble (``OSError``:
        permission, not a directory, disk full); 141 (128 + SIGPIPE), silently, where the reader of its
        output went away. Invalid arguments exit through argparse
        (``SystemExit``, status 2); any other exception is a bug and shows its traceback.
    """
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return args.func(args)
    except BrokenPipeError:  # the reader went away (``tlprob corpus | head``): stop quietly, as a shell tool does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error flushing stdout at exit
        return 128 + signal.SIGPIPE
    except (DataError, UsageError, ClusterError, OSError) as exc:
        print(f"tlprob: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
