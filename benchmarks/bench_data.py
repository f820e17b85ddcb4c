"""Data pipeline throughput: SUMO simulation (vehicle-hours per wall minute) and window extraction.

Run: ``.venv/bin/python benchmarks/bench_data.py`` (or ``make bench``); writes
``benchmarks/results/data.json``. Timings are wall clock on this machine, one process.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

from tlprob import shipped_fingerprints
from tlprob.data import WindowSpec, build_grid, default_corpus, extract_windows
from tlprob.data.sumo import CorpusSpec, plan_runs, simulate_run


def bench_simulation() -> dict:
    spec = CorpusSpec()
    runs = [r for r in plan_runs(spec) if r.run_id in (8, 17)]  # an AM and a PM peak run
    vehicle_hours = sim_seconds = steps = 0.0
    started = time.perf_counter()
    for run in runs:
        result = simulate_run(run, spec.simulation)
        tr = result.tracks
        vehicle_hours += tr.groupby("trip_id")["time"].agg(lambda t: t.iloc[-1] - t.iloc[0]).sum() / 3600.0
        sim_seconds += result.info["simulated_s"]
        steps += len(tr)
    wall = time.perf_counter() - started
    return {
        "runs": len(runs),
        "wall_s": round(wall, 2),
        "recorded_vehicle_hours": round(vehicle_hours, 2),
        "vehicle_hours_per_wall_minute": round(vehicle_hours / wall * 60.0, 1),
        "simulated_s_per_wall_s": round(sim_seconds / wall, 1),
        "recorded_rows_per_s": round(steps / wall),
    }


def bench_windows() -> dict:
    corpus = default_corpus()
    started = time.perf_counter()
    grid = build_grid(corpus, WindowSpec())
    t_grid = time.perf_counter() - started
    started = time.perf_counter()
    windows = extract_windows(grid)
    t_win = time.perf_counter() - started
    started = time.perf_counter()
    batch = windows.inputs(index=slice(0, 100_000))
    t_take = time.perf_counter() - started
    return {
        "corpus_rows": len(corpus.tracks),
        "grid_rows": len(grid),
        "windows": len(windows),
        "grid_s": round(t_grid, 2),
        "extract_s": round(t_win, 2),
        "windows_per_s": round(len(windows) / (t_grid + t_win)),
        "materialise_100k_windows_s": round(t_take, 3),
        "materialised_arrays": len(batch),
    }


def main() -> None:
    out = {
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "simulation": bench_simulation(),
        "windows": bench_windows(),
    }
    path = Path(__file__).parent / "results" / "data.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    out["shipped"] = shipped_fingerprints("corpus")
    path.write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
