"""The result of a forecast: particles, their summaries, pass/stop modes, densities and plots.

Particles are arrays ``(vehicle, particle, time)``; ``time`` is seconds after the origin t0
(``dt, 2·dt, .., T``). :meth:`Forecast.dataset` gives them as an xarray Dataset with exactly those
dims, named by trip id, with each vehicle's t0, signal status and mode probabilities and each
particle's outcome (:meth:`Forecast.save` writes it as netCDF or parquet);
:meth:`Forecast.to_inference_data` as ArviZ ``InferenceData`` (``chain`` = 1, ``draw`` = particle),
with the truth as ``observed_data`` where it is known, so ArviZ's summaries and plots work on them.

Pass/stop modes (:meth:`Forecast.modes`), by the rule of observed yellow-onset events
(:func:`tlprob.dynamics.outcomes`): a particle *stops* if it comes to rest before it is
``overshoot`` metres past the stop line (a short overshoot is still a stop), *passes* if it gets
farther first, and is *undecided* if neither happens within the horizon. The outcome follows what
happens after t0: a vehicle standing at t0 stops if it still stands at the end of the horizon or comes
to rest again after moving off, and passes if it drives past first. A pass whose crossing of
the line falls in a red is a red-light violation.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from tlprob import dynamics
from tlprob.data.io import atomic_write, save_figure
from tlprob.data.schema import Phase
from tlprob.inference.calibration import particle_quantiles

#: The file types :meth:`Forecast.save` writes: netCDF and parquet.
FILE_SUFFIXES = (".nc", ".parquet")
#: Smallest kernel bandwidth of the density estimates: metres for d, m/s for v.
BANDWIDTH_FLOOR = {"d": 0.05, "v": 0.05}
#: Units and long names of the particles' variables.
_PARTICLE_VARS = {
    "d": ("m", "distance to the stop line"),
    "v": ("m/s", "speed"),
    "a": ("m/s^2", "applied acceleration"),
    "fv_d": ("m", "front vehicle's distance to the stop line (NaN: none)"),
    "fv_v": ("m/s", "front vehicle's speed (NaN: none)"),
}
#: The columns of :meth:`Forecast.modes` in :meth:`Forecast.dataset`, with their long names.
_MODE_VARS = {
    "approaching": "short of the stop line at t0 (one past it trivially passes)",
    "p_pass": "probability of passing (share of particles, weighed by intent where drawn)",
    "p_stop": "probability of stopping (share of particles, weighed by intent where drawn)",
    "p_undecided": "probability of being undecided at the end of the horizon",
    "p_stop_bound": "probability of not being past the line at the end of the horizon (p_stop + p_undecided)",
    "red_violation_rate": "probability of passing and crossing the line in red",
    "decision_applied": "the particles' pass/stop intents were drawn from the decision model's P(stop)",
    "p_stop_decision": "the P(stop) the particles' intents were drawn from (NaN: no intent drawn)",
    "p_stop_intent": "share of particles that intend to stop (NaN: no intent drawn)",
    "p_stop_bound_if_stop": "share of the stop-intent particles that are stop-bound (NaN: none)",
    "p_stop_bound_if_go": "share of the go-intent particles that are stop-bound (NaN: none)",
    "ood_score": "how far the inputs at t0 lie from the training data, 0-1 (tlprob.policy.ood; NaN: not scored)",
    "out_of_distribution": "ood_score at or above tlprob.policy.ood.OOD_THRESHOLD",
}
#: Codes of :meth:`Forecast.outcomes`, in the order of the ``flag_meanings`` of ``outcome``.
_OUTCOME_CODES = {"undecided": -1, "stop": 0, "pass": 1}


def decision_meta(applied: np.ndarray, p_stop: np.ndarray, intent: np.ndarray) -> dict:
    """``meta["decision"]`` of a forecast whose particles drew pass/stop intents: where they were drawn
    (``applied``, (B,) bool), the P(stop) of each vehicle there (the prior they were drawn from, or a
    filter's posterior; None elsewhere) and the share of particles that intend to stop (``intent``, (B, P))."""
    share = (np.asarray(intent) == 1).mean(1)
    return {
        "applied": np.asarray(applied, bool).tolist(),
        "p_stop": [float(p) if a else None for p, a in zip(p_stop, applied)],
        "p_stop_intent": [float(x) if a else None for x, a in zip(share, applied)],
    }


@dataclass
class Forecast:
    """Forecast trajectories of B vehicles (SI units).

    Attributes:
        times: (F,) seconds after t0.
        d, v, a: (B, P, F) distance to the stop line, speed, applied acceleration; P = 1 for a
            deterministic forecast.
        d0, v0: (B,) the origin state (mean).
        tl_phase: (B, F) or (B, P, F) signal phases used over the horizon (int codes).
        signal_status: (B,) where the signal future came from (see :mod:`signal_future`).
        fv_d, fv_v: (B, P, F) the rolled-out front vehicle (NaN where there is none), or None where none
            is rolled out (no vehicle has one, or the HV's policy reads none: ``NoFV``, ``NoFVTL``).
        vehicle: (B,) ids: the request's trip ids where it named them, else 0..B-1.
        t0: (B,) forecast origins, s in the run's clock; NaN where the request gave none.
        meta: models, seed, particles, whether deterministic.
        ood_score: (B,) how far each vehicle's inputs at t0 lie from the policies' training data
            (:mod:`tlprob.policy.ood`), or None where the models have no OOD quantiles.
        margins: the conformal margins of a calibrated forecast, {"d": {level: (F,)}, "v": {...}} (m,
            m/s), which :meth:`interval` adds to the particles' central intervals; None: not calibrated.
        rollout_outcomes: per particle (B, P), the outcome codes and red violations of the rollout
            (:meth:`outcomes`), kept where calibration rescaled ``d`` and ``v`` after it; None: decided
            from ``d`` and ``v``.
        intent: per particle (B, P) int8, the pass/stop intent the particle was drawn with (1 stop,
            -1 go, 0 none: a driver not deciding at t0), or None where no vehicle had one drawn.

    A calibrated forecast (``meta["calibrated"]``, :class:`tlprob.inference.calibration.Calibration`)
    has ``d`` and ``v`` rescaled per step about the particle median; its modes are those of the
    rollout, and ``a`` is the rollout's.
    """

    times: np.ndarray
    d: np.ndarray
    v: np.ndarray
    a: np.ndarray
    d0: np.ndarray
    v0: np.ndarray
    tl_phase: np.ndarray
    signal_status: np.ndarray
    fv_d: np.ndarray | None = None
    fv_v: np.ndarray | None = None
    vehicle: np.ndarray | None = None
    t0: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    ood_score: np.ndarray | None = None
    margins: dict | None = None
    rollout_outcomes: tuple[np.ndarray, np.ndarray] | None = None
    intent: np.ndarray | None = None

    def __post_init__(self):
        B = self.n_vehicles
        self.vehicle = np.arange(B) if self.vehicle is None else np.asarray(self.vehicle)
        self.t0 = np.full(B, np.nan) if self.t0 is None else np.asarray(self.t0, float)

    @property
    def n_vehicles(self) -> int:
        """B, the vehicles forecast."""
        return self.d.shape[0]

    @property
    def n_particles(self) -> int:
        """P, the particles per vehicle (1 for a deterministic forecast)."""
        return self.d.shape[1]

    def resampled(self, ancestors: np.ndarray) -> Forecast:
        """The forecast of particles ``ancestors`` (B, P') (indices into each vehicle's P particles)."""
        pick = lambda x: None if x is None else np.take_along_axis(x, ancestors[..., None], axis=1)
        return Forecast(
            times=self.times,
            d=pick(self.d),
            v=pick(self.v),
            a=pick(self.a),
            d0=self.d0,
            v0=self.v0,
            tl_phase=pick(self.tl_phase) if self.tl_phase.ndim == 3 else self.tl_phase,
            signal_status=self.signal_status,
            fv_d=pick(self.fv_d),
            fv_v=pick(self.fv_v),
            vehicle=self.vehicle,
            t0=self.t0,
            meta=dict(self.meta),
            ood_score=self.ood_score,
            margins=self.margins,
            rollout_outcomes=None
            if self.rollout_outcomes is None
            else tuple(np.take_along_axis(x, ancestors, axis=1) for x in self.rollout_outcomes),
            intent=None if self.intent is None else np.take_along_axis(self.intent, ancestors, axis=1),
        )

    # ------------------------------------------------------------------ views
    def dataset(self):
        """Particles as an xarray Dataset with dims ``(vehicle, particle, time)``, netCDF-safe.

        Coordinates: ``vehicle`` (:attr:`vehicle`, the trip ids), ``particle`` and ``time`` (s after t0,
        rounded to 1e-9 s, so that ``sel(time=0.6)`` finds the grid's 0.6000000000000001). Variables,
        with ``units`` (``1``: a share) and ``long_name``: the particles ``d``, ``v``, ``a`` (and ``fv_d``,
        ``fv_v``); per vehicle ``t0``, ``d0``, ``v0``, ``signal_status``, the columns of :meth:`modes`; per particle
        ``outcome`` (the codes of :meth:`outcomes`, named by CF ``flag_values``/``flag_meanings``),
        ``red_violation`` and, where drawn, ``intent``; ``tl_phase``, the signal phase the step to ``time``
        was driven under (the phase at ``time - dt``; per particle where the future was sampled).
        Attributes: :attr:`meta`, numbers and strings as they are, bools as 0/1, dicts and lists as JSON
        strings named ``<key>_json`` (``decision_json``).
        """
        import xarray as xr

        described = lambda units, long_name: {"units": units, "long_name": long_name}
        particles, vehicles = ("vehicle", "particle", "time"), ("vehicle",)
        data = {
            name: (particles, x, described(*_PARTICLE_VARS[name]))
            for name in _PARTICLE_VARS
            if (x := getattr(self, name)) is not None
        }
        data |= {
            "t0": (vehicles, self.t0, described("s", "forecast origin in the run's clock (NaN: not given)")),
            "d0": (vehicles, self.d0, described("m", "distance to the stop line at t0 (the origin's mean)")),
            "v0": (vehicles, self.v0, described("m/s", "speed at t0 (the origin's mean)")),
            "signal_status": (
                vehicles,
                self.signal_status,
                {"long_name": "where the signal over the horizon came from: v2i, given, sampled, held or none"},
            ),
        }
        modes = self.modes()
        data |= {
            name: (
                vehicles,
                modes[name].to_numpy(),
                {"long_name": long_name} | ({} if modes[name].dtype == bool else {"units": "1"}),
            )
            for name, long_name in _MODE_VARS.items()
        }
        outcome, red = self.outcomes()
        data["outcome"] = (
            ("vehicle", "particle"),
            outcome.astype(np.int8),
            {
                "long_name": "how the particle ends the horizon",
                "flag_values": np.array(list(_OUTCOME_CODES.values()), np.int8),
                "flag_meanings": " ".join(_OUTCOME_CODES),
            },
        )
        data["red_violation"] = (
            ("vehicle", "particle"),
            red,
            {"long_name": "the particle passes, crossing the line in red"},
        )
        if self.intent is not None:
            data["intent"] = (
                ("vehicle", "particle"),
                self.intent.astype(np.int8),
                {
                    "long_name": "the pass/stop intent the particle was drawn with",
                    "flag_values": np.array([1, -1, 0], np.int8),
                    "flag_meanings": "stop go none",
                },
            )
        phase_dims = particles if self.tl_phase.ndim == 3 else ("vehicle", "time")
        data["tl_phase"] = (
            phase_dims,
            self.tl_phase.astype(np.int8),
            {
                "long_name": "signal phase the step to time was driven under (the phase at time - dt)",
                "flag_values": np.array([int(p) for p in Phase], np.int8),
                "flag_meanings": " ".join(p.name for p in Phase),
            },
        )
        coords = {
            "vehicle": ("vehicle", self.vehicle, {"long_name": "trip id (0..B-1 where the request named none)"}),
            "particle": ("particle", np.arange(self.n_particles), {"long_name": "particle (exchangeable draws)"}),
            "time": ("time", np.round(self.times, 9), described("s", "time after t0")),
        }
        return xr.Dataset(data, coords=coords, attrs=_netcdf_attrs(self.meta))

    def save(self, path: str | os.PathLike) -> Path:
        """Write :meth:`dataset` to ``path`` atomically (a temporary file beside it, then a rename); returns the path.

        ``.nc``: netCDF (h5netcdf), the Dataset as it is. ``.parquet``: one row per vehicle, particle and
        time (per-vehicle and per-particle variables repeat along the rows); the Dataset's attributes are
        the table's pandas ``attrs`` (``pd.read_parquet(path).attrs``), with each column's own (units,
        long names, flags) under ``column_attrs``.

        The netCDF file is made in memory and written in one go, so that a full disk is an ``OSError``: HDF5
        writing to a full disk itself ends in a ``RuntimeError`` as it closes the file (and crashed Python).

        Raises:
            ValueError: ``path`` ends in neither (:data:`FILE_SUFFIXES`).
            OSError: the file system refused the write (the earlier file at ``path`` is kept).
        """
        path = Path(path)
        ds = self.dataset()
        if path.suffix == ".nc":
            data = ds.to_netcdf(engine="h5netcdf")
            atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))
        elif path.suffix == ".parquet":
            table = ds.to_dataframe().reset_index()
            attrs = ds.attrs | {"column_attrs": {name: ds[name].attrs for name in ds.variables}}
            table.attrs = json.loads(json.dumps(attrs, default=_listed))
            atomic_write(path, lambda tmp: table.to_parquet(tmp, index=False))
        else:
            raise ValueError(
                f"The 'path' of Forecast.save must end in {' or '.join(FILE_SUFFIXES)}. Got {str(path)!r} instead."
            )
        return path

    def to_inference_data(self, truth: dict[str, np.ndarray] | None = None):
        """ArviZ InferenceData of the particles d (m), v (m/s) and a (m/s²), dims (chain = 1, draw = particle,
        vehicle, time), with the coordinates, units and attributes of :meth:`dataset`.

        The same particles fill the three groups ArviZ reads them from: ``predictions`` (forecasts of
        what is not observed yet), ``posterior`` (read by ``az.summary``, ``plot_posterior`` and
        ``plot_forest``) and ``posterior_predictive`` (``plot_ppc``, against ``observed_data``).
        ``predictions_constant_data`` holds each vehicle's t0 (s), d0 (m) and v0 (m/s).

        Args:
            truth: what happened, for ``observed_data``: (B, F) arrays of any of ``d``, ``v``, ``a`` at
                :attr:`times` after t0, in the units above.

        Raises:
            ValueError: ``truth`` names another variable or holds another shape.
        """
        import arviz as az
        import xarray as xr

        ds = self.dataset()
        draws = ds[["d", "v", "a"]].rename(particle="draw").expand_dims(chain=[0])
        draws = draws.transpose("chain", "draw", "vehicle", "time")
        groups = {
            "posterior": draws,
            "posterior_predictive": draws,
            "predictions": draws,
            "predictions_constant_data": ds[["t0", "d0", "v0"]],
        }
        if truth is not None:
            shape = (self.n_vehicles, len(self.times))
            bad = {
                name: np.shape(x) for name, x in truth.items() if name not in draws.data_vars or np.shape(x) != shape
            }
            if bad:
                raise ValueError(
                    f"The 'truth' of Forecast.to_inference_data must map d, v or a to {shape} arrays. "
                    f"Got {bad} instead."
                )
            observed = {name: (("vehicle", "time"), np.asarray(x, float), ds[name].attrs) for name, x in truth.items()}
            groups["observed_data"] = xr.Dataset(observed, coords={"vehicle": ds["vehicle"], "time": ds["time"]})
        return az.InferenceData(**groups)

    def mean(self, var: str = "d") -> np.ndarray:
        """Mean (B, F) of ``var`` (``d`` m, ``v`` m/s, ``a`` m/s²) over particles."""
        return getattr(self, var).mean(axis=1)

    def quantiles(self, q, var: str = "d") -> np.ndarray:
        """Quantiles ``(len(q), B, F)`` of ``var`` (``d`` m, ``v`` m/s, ``a`` m/s²) over particles; ``q`` in [0, 1]."""
        return particle_quantiles(getattr(self, var), q)

    def interval(self, level: float = 0.9, var: str = "d") -> np.ndarray:
        """Central interval (B, F, 2) of ``level`` of ``var`` (``d`` m, ``v`` m/s): the particles'
        ``(1 ± level) / 2`` quantiles, widened by the conformal margin of a calibrated forecast where
        ``level`` is one it was fitted for (:data:`tlprob.inference.calibration.LEVELS`); speeds are
        floored at 0."""
        if not 0 < level < 1:
            raise ValueError(f"The 'level' parameter of interval must be in (0, 1). Got {level!r} instead.")
        lo, hi = self.quantiles([(1 - level) / 2, (1 + level) / 2], var)
        margin = (self.margins or {}).get(var, {}).get(level)
        if margin is not None:
            lo, hi = lo - margin, hi + margin
        if var == "v":
            lo, hi = np.maximum(lo, 0.0), np.maximum(hi, 0.0)
        return np.stack([lo, hi], -1)

    def hdi(self, prob: float = 0.9, var: str = "d") -> np.ndarray:
        """Highest-density intervals (B, F, 2) of ``var`` (ArviZ, per vehicle and time)."""
        import arviz as az

        x = getattr(self, var)  # (B, P, F)
        return np.stack([az.hdi(x[b][None], hdi_prob=prob) for b in range(self.n_vehicles)])  # (1, P, F) per vehicle

    # ------------------------------------------------------------------ densities
    def bandwidth(self, var: str) -> np.ndarray:
        """Gaussian-kernel bandwidths (B, F): Silverman's rule, floored (stopped vehicles are not delta peaks)."""
        x = getattr(self, var)
        sd = x.std(axis=1)
        iqr = np.subtract(*particle_quantiles(x, [0.75, 0.25]))
        h = 0.9 * np.minimum(sd, iqr / 1.34 + 1e-12) * self.n_particles ** (-0.2)
        return np.maximum(np.where(h > 0, h, sd), BANDWIDTH_FLOOR[var])

    def log_density(self, var: str, values: np.ndarray) -> np.ndarray:
        """Kernel density estimate of the marginal of ``var`` at each time, evaluated at ``values`` (B, F)."""
        x = getattr(self, var)  # (B, P, F)
        h = self.bandwidth(var)[:, None, :]
        z = (values[:, None, :] - x) / h
        from scipy.special import logsumexp

        return logsumexp(-0.5 * z * z, axis=1) - np.log(self.n_particles * h[:, 0] * np.sqrt(2 * np.pi))

    # ------------------------------------------------------------------ modes
    def outcomes(self) -> tuple[np.ndarray, np.ndarray]:
        """Per particle (B, P): outcome code (1 pass, 0 stop, -1 undecided) and whether a pass ran a red
        (:attr:`rollout_outcomes` where it is set)."""
        if self.rollout_outcomes is not None:
            return self.rollout_outcomes
        outcome, crossed_at = dynamics.outcomes(self.d, self.v, np.asarray(self.v0)[:, None])
        F = self.d.shape[-1]
        phase = self.tl_phase if self.tl_phase.ndim == 3 else np.broadcast_to(self.tl_phase[:, None, :], self.d.shape)
        k = np.minimum(crossed_at, F - 1)
        red = np.take_along_axis(phase, k[..., None], axis=-1)[..., 0] == int(Phase.R)
        return outcome, (outcome == 1) & red

    def stop_bound(self) -> np.ndarray:
        """Per particle (B, P): bound to stop -- it has not passed by the end of the horizon: it stopped,
        or is undecided, still short of ``overshoot`` metres past the line (the stop mode of the
        forecaster's decision model; a driver still creeping toward the line 8 s after yellow onset
        is a stopper, and over a 5 s horizon one short of the line is rarely a red-light runner)."""
        return self._stop_bound(self.outcomes()[0])

    @staticmethod
    def _stop_bound(outcome: np.ndarray) -> np.ndarray:
        return outcome != 1

    def modes(self, frame: bool = True) -> pd.DataFrame | dict[str, np.ndarray]:
        """Per vehicle: probabilities of pass, stop, undecided and the red-light-violation rate (a table, or
        with ``frame=False`` its columns as a dict of (B,) arrays, without the cost of building a table).

        Vehicles already past the line at t0 (``approaching`` False) trivially pass. ``p_stop_bound`` is the
        probability of :meth:`stop_bound`, ``p_stop + p_undecided``. ``decision_applied`` says where the
        particles' intents were drawn from the decision model's P(stop) (``meta["decision"]``), there
        ``p_stop_decision`` (the prior, or a filter's posterior; NaN elsewhere), and ``p_stop_intent`` the
        share of particles that intend to stop (NaN elsewhere), which ``p_stop_bound`` follows as far as the
        drivers keep their intent:
        ``p_stop_bound_if_stop`` and ``p_stop_bound_if_go`` are the stop-bound shares of the particles of
        either intent (1 and 0 where every particle keeps it; NaN where none has it). ``ood_score`` is
        :attr:`ood_score` (NaN where not scored) and ``out_of_distribution`` flags the vehicles at or above
        :data:`tlprob.policy.ood.OOD_THRESHOLD`.

        Each probability is the share of particles with that outcome; where intents were drawn and both
        intents have particles, it is instead each intent's share weighed by the P(stop) the intents were
        drawn from (``meta["decision"]["p_stop"]``), ``p·share|stop + (1 - p)·share|go``: the same expectation
        without the noise of how many particles happened to draw each intent.
        """
        from tlprob.policy.ood import OOD_THRESHOLD

        outcome, red = self.outcomes()
        events = {
            "p_pass": outcome == 1,
            "p_stop": outcome == 0,
            "p_undecided": outcome == -1,
            "p_stop_bound": self._stop_bound(outcome),
            "red_violation_rate": red,
        }
        p = {name: x.mean(1) for name, x in events.items()}
        decision = self.meta.get("decision", {})
        applied = np.asarray(decision.get("applied", np.zeros(self.n_vehicles, bool)), bool)
        drawn_from = np.array(
            [np.nan if q is None else q for q in decision.get("p_stop", [None] * len(applied))], float
        )
        p_stop_intent, if_stop, if_go = (np.full(self.n_vehicles, np.nan) for _ in range(3))
        if self.intent is not None:
            p_stop_intent = np.where(applied, (self.intent == 1).mean(1), np.nan)
            stop, go = self.intent == 1, self.intent == -1
            weighed = applied & stop.any(1) & go.any(1) & np.isfinite(drawn_from)
            with np.errstate(invalid="ignore"):
                given = lambda x, z: np.where(applied, (x & z).sum(1) / z.sum(1), np.nan)
                by_intent = {name: (given(x, stop), given(x, go)) for name, x in events.items()}
                for name, (of_stop, of_go) in by_intent.items():
                    p[name] = np.where(weighed, drawn_from * of_stop + (1 - drawn_from) * of_go, p[name])
                if_stop, if_go = by_intent["p_stop_bound"]
        ood = np.full(self.n_vehicles, np.nan) if self.ood_score is None else np.asarray(self.ood_score, float)
        columns = {
            "approaching": self.d0 > 0,
            **p,
            "decision_applied": applied,
            "p_stop_decision": np.where(applied, drawn_from, np.nan),
            "p_stop_intent": p_stop_intent,
            "p_stop_bound_if_stop": if_stop,
            "p_stop_bound_if_go": if_go,
            "ood_score": ood,
            "out_of_distribution": ood >= OOD_THRESHOLD,
        }
        return pd.DataFrame(columns) if frame else columns

    def mode_mean(self, mode: str, var: str = "d") -> np.ndarray:
        """Mean trajectory (B, F) of the particles in ``mode`` (``pass``, ``stop``, ``undecided``); NaN if none."""
        code = _OUTCOME_CODES[mode]
        outcome, _ = self.outcomes()
        x = getattr(self, var)
        w = (outcome == code)[..., None]
        with np.errstate(invalid="ignore"):
            return (x * w).sum(1) / w.sum(1)

    # ------------------------------------------------------------------ plots
    def plot(
        self,
        vehicle: int = 0,
        path=None,
        truth: tuple[np.ndarray, np.ndarray] | None = None,
        title: str | None = None,
        by_mode: bool = False,
        ax=None,
    ):
        """Fan chart of d (m) and v (m/s) against time after t0 (s), with the mean trajectory of each mode
        and its probability.

        Args:
            vehicle: which vehicle of the batch.
            path: write the figure to this file (PNG, SVG, ...: the format its suffix names), atomically,
                and close it.
            truth: ``(d, v)`` observed over the horizon, drawn dashed.
            by_mode: one fan per mode (pass green, stop red: 50% and 90% bands of that mode's particles)
                instead of one fan over all particles (50/80/95% bands).
            ax: two matplotlib axes (d, v) to draw into; a new figure if None.
        """
        import matplotlib.pyplot as plt

        modes = self.modes().iloc[vehicle]
        outcome, _ = self.outcomes()
        if ax is None:
            fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
        else:
            axes = ax
            fig = axes[0].figure
        colors = {"pass": "tab:green", "stop": "tab:red", "undecided": "tab:gray"}
        for a, var, unit in zip(axes, ("d", "v"), ("m", "m/s")):
            x = getattr(self, var)[vehicle]
            if by_mode:
                for mode, code in (("pass", 1), ("stop", 0), ("undecided", -1)):
                    own = x[outcome[vehicle] == code]
                    if len(own) < 2:
                        continue
                    for lo, alpha in ((0.05, 0.15), (0.25, 0.3)):
                        q = np.quantile(own, [lo, 1 - lo], axis=0)
                        a.fill_between(self.times, q[0], q[1], color=colors[mode], alpha=alpha, lw=0)
                    a.plot(
                        self.times, own.mean(0), color=colors[mode], lw=2, label=f"{mode} (p={modes[f'p_{mode}']:.2f})"
                    )
            else:
                for lo, alpha in ((0.025, 0.15), (0.1, 0.25), (0.25, 0.35)):
                    q = np.quantile(x, [lo, 1 - lo], axis=0)
                    a.fill_between(
                        self.times,
                        q[0],
                        q[1],
                        color="tab:blue",
                        alpha=alpha,
                        lw=0,
                        label=f"{round(100 * (1 - 2 * lo))}% band",
                    )
                for mode in ("pass", "stop"):
                    p = modes[f"p_{mode}"]
                    if p > 0:
                        a.plot(
                            self.times,
                            self.mode_mean(mode, var)[vehicle],
                            color=colors[mode],
                            lw=2,
                            label=f"{mode} (p={p:.2f})",
                        )
            if truth is not None:
                a.plot(self.times, truth[0 if var == "d" else 1], "k--", lw=1.5, label="observed")
            a.set_ylabel(f"{var}, {unit}")
            a.grid(alpha=0.3)
        axes[0].axhline(0, color="k", lw=0.8)
        axes[0].legend(fontsize=7, loc="best")
        axes[1].set_xlabel("time after t0, s")
        bands = "per mode: 50/90% bands" if by_mode else "50/80/95% bands"
        axes[0].set_title(
            title
            or f"vehicle {self.vehicle[vehicle]}: {self.n_particles} particles, {bands}, "
            f"signal {self.signal_status[vehicle]}",
            fontsize=9,
        )
        if ax is None:
            fig.tight_layout()
        if path is not None:
            save_figure(fig, path, dpi=120)
        return fig


def _netcdf_attrs(meta: dict) -> dict:
    """netCDF-safe attributes of ``meta``: numbers and strings as they are, bools as 0/1, anything else
    (dicts, lists, None) as a JSON string under ``<key>_json``."""
    attrs = {}
    for key, value in meta.items():
        if isinstance(value, (bool, np.bool_)):
            attrs[key] = int(value)
        elif isinstance(value, (int, float, str, np.number)):
            attrs[key] = value.item() if isinstance(value, np.number) else value
        else:
            attrs[f"{key}_json"] = json.dumps(value, default=_listed)
    return attrs


def _listed(x):
    """A numpy array or scalar as JSON can hold it (for ``json.dumps``)."""
    return x.tolist()
