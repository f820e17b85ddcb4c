"""Generate a whole corpus: draw a family of sites, plan runs over the day, simulate them, add sensor noise.

Every random draw descends from one seed through :class:`numpy.random.SeedSequence`, so the same
:class:`CorpusSpec` gives the same corpus, bit for bit; any single run can be regenerated alone
(:func:`regenerate_run`), which is how the test suite proves the shipped corpus reproducible.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd

from tlprob.data.io import Corpus, json_tuples
from tlprob.data.noise import SensorNoise, add_sensor_noise
from tlprob.data.schema import validate_tracks
from tlprob.data.signals import SignalTimeline
from tlprob.data.sumo.family import FamilySpec, Site, draw_sites
from tlprob.data.sumo.simulate import RunResult, RunSpec, SimulationConfig, simulate_run, simulate_runs
from tlprob.distributed import Runner

GENERATOR_VERSION = 2
#: Column order of generated tracks tables.
TRACK_ORDER = [
    "trip_id",
    "run_id",
    "site_id",
    "vehicle_id",
    "signal_group",
    "time",
    "tod",
    "d",
    "v",
    "a",
    "fv_present",
    "fv_range",
    "fv_range_rate",
    "fv_id",
    "fv_length",
    "tl_phase",
    "tl_elapsed",
    "d_true",
    "v_true",
    "a_true",
    "fv_range_true",
    "fv_range_rate_true",
]


#: The random stream the sites are drawn from (beside the runs' streams of the same seed).
FAMILY_STREAM = 0x5173
#: The family's sensors: the default white errors, a slow GPS bias and logger dropouts.
FAMILY_NOISE = SensorNoise(d_bias_sigma=0.5, dropout_rate=0.004)


@dataclass(frozen=True)
class CorpusSpec:
    """How a corpus is made.

    Attributes:
        seed: root of every random draw.
        n_runs: number of simulation runs; run k starts in hour ``k * 24 / n_runs`` of the day
            (plus a random offset), so the day is covered evenly, at site ``k % n_sites``.
        duration: recorded departures per run, s.
        warmup: unrecorded start-up per run, s.
        n_sites: number of intersections drawn from ``family``.
        family: what the sites are drawn from.
        simulation: drivers, demand and recording shared by all runs (before each site's own mix).
        noise: the sensor-noise model.
    """

    seed: int = 20261214
    n_runs: int = 36
    duration: float = 720.0
    warmup: float = 240.0
    n_sites: int = 12
    family: FamilySpec = field(default_factory=FamilySpec)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    noise: SensorNoise = field(default_factory=lambda: FAMILY_NOISE)

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields, the nested configs as dicts; inverse of :meth:`from_dict`."""
        return asdict(self) | {"simulation": self.simulation.to_dict(), "noise": self.noise.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> CorpusSpec:
        """Rebuild a spec from :meth:`to_dict` output (JSON lists become tuples again)."""
        d = dict(d)
        sim = SimulationConfig.from_dict(d.pop("simulation"))
        noise = SensorNoise.from_dict(d.pop("noise"))
        family = FamilySpec(**json_tuples(d.pop("family")))
        return cls(**d, family=family, simulation=sim, noise=noise)

    def sites(self) -> list[Site]:
        """The corpus's sites, drawn from ``seed`` (every two differing in ``family.min_differences`` attributes)."""
        return draw_sites(self.family, self.n_sites, np.random.default_rng([self.seed, FAMILY_STREAM]))


def plan_runs(spec: CorpusSpec, sites: list[Site] | None = None) -> list[RunSpec]:
    """The runs of a corpus: time of day, site and seed of each, all drawn from ``spec.seed``; run ``k`` at
    ``sites[k % len(sites)]`` (default: :meth:`CorpusSpec.sites`, so ``spec.n_sites`` of them).

    Run ``k`` starts at a random time in the ``k``-th of ``n_runs`` equal slots of the day such that it
    ends within the slot; runs longer than their slot start at its beginning (they overlap in time
    of day, which independent simulations may).
    """
    runs = []
    sites = spec.sites() if sites is None else sites
    slot = 24.0 / spec.n_runs
    jitter = max(0.0, slot - (spec.warmup + spec.duration) / 3600.0)  # h
    for k, child in enumerate(np.random.SeedSequence(spec.seed).spawn(spec.n_runs)):
        rng = np.random.default_rng(child)
        tod_start = (k * slot + rng.uniform(0.0, jitter)) % 24.0
        runs.append(
            RunSpec(
                run_id=k,
                seed=int(rng.integers(2**31 - 1)),
                tod_start=round(float(tod_start), 4),
                warmup=spec.warmup,
                duration=spec.duration,
                site=sites[k % len(sites)],
            )
        )
    return runs


def finish_run(result: RunResult, run: RunSpec, noise: SensorNoise) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Add sensor noise and the signal columns to one run's truth; returns ``(tracks, signals)``."""
    rng = np.random.default_rng([run.seed, 1])
    tracks = add_sensor_noise(result.tracks, noise, rng)
    timeline = SignalTimeline.from_frame(result.signals)
    phase = np.empty(len(tracks), dtype=np.int8)
    elapsed = np.empty(len(tracks), dtype=np.float64)
    for group, idx in tracks.groupby("signal_group", sort=True).indices.items():
        phase[idx], elapsed[idx] = timeline.state_at(run.run_id, group, tracks["time"].to_numpy()[idx])
    tracks["tl_phase"] = phase
    tracks["tl_elapsed"] = elapsed
    return tracks[TRACK_ORDER], result.signals


def generate_corpus(
    spec: CorpusSpec = CorpusSpec(), runner: Runner | None = None, sites: list[Site] | None = None
) -> Corpus:
    """Simulate every run of ``spec`` (a chunk each on ``runner``; default: serially, no progress bar) and
    assemble the validated corpus (with its drivers and metadata). The corpus does not depend on where
    the runs ran: each run has its own seed. ``sites``: simulate these instead of ``spec``'s own (for
    example new runs at another corpus's sites); ``meta["sites"]`` says which ran."""
    runs = plan_runs(spec, sites)
    results = simulate_runs(runs, spec.simulation, runner)
    parts = [finish_run(res, run, spec.noise) for res, run in zip(results, runs)]
    tracks = pd.concat([p[0] for p in parts], ignore_index=True)
    signals = pd.concat([p[1] for p in parts], ignore_index=True)
    tracks, report = validate_tracks(tracks, source="generated corpus")
    drivers = pd.concat([r.drivers for r in results])
    meta = {
        "generator": "tlprob simulate",
        "generator_version": GENERATOR_VERSION,
        "spec": spec.to_dict(),
        "sites": list({r.site.site_id: r.site.to_dict() for r in runs}.values()),
        "runs": [r.to_dict() | {"info": res.info} for r, res in zip(runs, results)],
    }
    return Corpus(tracks=tracks, signals=SignalTimeline.from_frame(signals), meta=meta, report=report, drivers=drivers)


def regenerate_run(meta: dict, run_id: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Re-simulate one run of a corpus from its metadata; returns ``(tracks, signals)`` as generated."""
    spec = CorpusSpec.from_dict(meta["spec"])
    run = next(
        RunSpec.from_dict({k: v for k, v in r.items() if k != "info"}) for r in meta["runs"] if r["run_id"] == run_id
    )
    return finish_run(simulate_run(run, spec.simulation), run, spec.noise)
