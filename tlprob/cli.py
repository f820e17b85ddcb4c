"""The ``tlprob`` command line. Every command is a thin layer over the Python API."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from tlprob.errors import DataError


def _simulate(args: argparse.Namespace) -> int:
    from tlprob.data.sumo.corpus import CorpusSpec, generate_corpus
    from tlprob.data.summary import summarize

    spec = CorpusSpec(seed=args.seed, n_runs=args.runs, duration=args.duration)
    started = time.perf_counter()
    corpus = generate_corpus(spec, workers=args.workers, progress=not args.quiet)
    out = corpus.save(args.out, fmt=args.format)
    print(f"wrote {out} in {time.perf_counter() - started:.0f} s")
    print(summarize(corpus).to_text())
    return 0


def _corpus(args: argparse.Namespace) -> int:
    from tlprob.data import default_corpus, load_corpus
    from tlprob.data.summary import plot_dilemma, summarize

    corpus = load_corpus(args.path) if args.path else default_corpus()
    summary = summarize(corpus)
    print(summary.to_text())
    if args.plot:
        print(f"wrote {plot_dilemma(summary, args.plot)}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "trips": summary.trips, "rows": summary.rows, "runs": summary.runs, "vehicle_hours": summary.vehicle_hours,
            "windows": summary.windows.to_dict(), "dilemma": summary.dilemma.to_dict(orient="index"),
        }, indent=2, default=float))
    return 0


def _track(args: argparse.Namespace) -> int:
    from tlprob.data import default_corpus, load_corpus
    from tlprob.tracking import TrackerParams, estimate_params, track
    from tlprob.tracking.assess import nees_test, rmse_table

    corpus = load_corpus(args.path) if args.path else default_corpus()
    params = TrackerParams()
    if args.fit:
        print(f"fitting tracker noise on {min(args.fit_trips, corpus.tracks.trip_id.nunique())} trips ...")
        params = estimate_params(corpus.tracks, params, max_tracks=args.fit_trips, fit_measurement=not args.known_sensors)
        print(json.dumps(params.to_dict(), indent=2))
    tracked, report = track(corpus, params, progress=not args.quiet)
    print(report)
    if "d_true" in tracked.tracks:
        print(rmse_table(tracked.tracks).round(4).to_string())
        print(nees_test(tracked.tracks).round(3).to_string())
    if args.out:
        print(f"wrote {tracked.save(args.out)}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from tlprob.data import default_corpus
    from tlprob.data.summary import plot_dilemma, summarize

    out = Path(args.out)
    summary = summarize(default_corpus())
    print(summary.to_text())
    print(f"wrote {plot_dilemma(summary, out / 'dilemma_zone.png')}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tlprob", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log what loaders drop and why")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="generate a SUMO corpus (tracks, signals, drivers, meta)")
    p.add_argument("--out", required=True, help="corpus directory to write")
    p.add_argument("--runs", type=int, default=24, help="simulation runs, spread over the day (default 24)")
    p.add_argument("--duration", type=float, default=720.0, help="recorded departures per run, s (default 720)")
    p.add_argument("--seed", type=int, default=20261214, help="root seed (default: the embedded corpus's)")
    p.add_argument("--workers", type=int, default=2, help="parallel SUMO processes (default 2)")
    p.add_argument("--format", choices=("parquet", "csv"), default="parquet")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_simulate)

    p = sub.add_parser("corpus", help="summarise a corpus: windows per scenario and split, dilemma-zone table")
    p.add_argument("path", nargs="?", help="corpus directory (default: the embedded corpus)")
    p.add_argument("--plot", help="write the dilemma-zone plot to this PNG")
    p.add_argument("--json", help="write the summary as JSON")
    p.set_defaults(func=_corpus)

    p = sub.add_parser("track", help="Kalman-filter and RTS-smooth every trip and lead track of a corpus")
    p.add_argument("path", nargs="?", help="corpus directory (default: the embedded corpus)")
    p.add_argument("--out", help="write the tracked corpus (tracks with *_est, *_filt, cov_filt_* columns) here")
    p.add_argument("--fit", action="store_true", help="first fit the noise parameters to this corpus (max likelihood)")
    p.add_argument("--fit-trips", type=int, default=100, help="trips used by --fit (default 100)")
    p.add_argument("--known-sensors", action="store_true", help="with --fit: keep the measurement sigmas, fit the process only")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_track)

    p = sub.add_parser("demo", help="the main job on the embedded corpus")
    p.add_argument("--out", default="out/demo", help="output directory (default out/demo)")
    p.set_defaults(func=_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except DataError as exc:
        print(f"tlprob: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
