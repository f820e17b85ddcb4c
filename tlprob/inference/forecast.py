"""The result of a forecast: particles, their summaries, pass/stop modes, densities and plots.

Particles are arrays ``(vehicle, particle, time)``; ``time`` is seconds after the origin t0
(``dt, 2·dt, .., T``). :meth:`Forecast.dataset` gives them as an xarray Dataset with exactly those
dims; :meth:`Forecast.to_inference_data` as ArviZ ``InferenceData`` (``posterior_predictive``,
``chain`` = 1, ``draw`` = particle) so ArviZ's summaries and HDIs work on them.

Pass/stop modes (:meth:`Forecast.modes`), defined as for observed yellow-onset events
(:class:`tlprob.data.events.EventSpec`): a particle *stops* if it comes to rest before it is
``overshoot`` metres past the stop line (a short overshoot is still a stop), *passes* if it gets
farther first, and is *undecided* if neither happens within the horizon. A pass whose crossing of
the line falls in a red is a red-light violation.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from tlprob.data.events import EventSpec
from tlprob.data.io import atomic_write, save_figure
from tlprob.data.schema import Phase

_EVENTS = EventSpec()
#: The file types :meth:`Forecast.save` writes: netCDF and parquet.
FILE_SUFFIXES = (".nc", ".parquet")
#: Smallest kernel bandwidth of the density estimates: metres for d, m/s for v.
BANDWIDTH_FLOOR = {"d": 0.05, "v": 0.05}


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
        fv_d, fv_v: (B, P, F) the rolled-out front vehicle (NaN where there is none), or None.
        meta: models, seed, particles, whether deterministic.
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
    meta: dict = field(default_factory=dict)

    @property
    def n_vehicles(self) -> int:
        """B, the vehicles forecast."""
        return self.d.shape[0]

    @property
    def n_particles(self) -> int:
        """P, the particles per vehicle (1 for a deterministic forecast)."""
        return self.d.shape[1]

    def resampled(self, ancestors: np.ndarray) -> "Forecast":
        """The forecast of particles ``ancestors`` (B, P') (indices into each vehicle's P particles)."""
        pick = lambda x: None if x is None else np.take_along_axis(x, ancestors[..., None], axis=1)
        return Forecast(times=self.times, d=pick(self.d), v=pick(self.v), a=pick(self.a), d0=self.d0, v0=self.v0,
                        tl_phase=pick(self.tl_phase) if self.tl_phase.ndim == 3 else self.tl_phase,
                        signal_status=self.signal_status, fv_d=pick(self.fv_d), fv_v=pick(self.fv_v), meta=dict(self.meta))

    # ------------------------------------------------------------------ views
    def dataset(self):
        """Particles as an xarray Dataset with dims ``(vehicle, particle, time)``."""
        import xarray as xr

        coords = {"vehicle": np.arange(self.n_vehicles), "particle": np.arange(self.n_particles), "time": self.times}
        data = {"d": (("vehicle", "particle", "time"), self.d, {"units": "m", "long_name": "distance to stop line"}),
                "v": (("vehicle", "particle", "time"), self.v, {"units": "m/s", "long_name": "speed"}),
                "a": (("vehicle", "particle", "time"), self.a, {"units": "m/s^2", "long_name": "acceleration"})}
        if self.fv_d is not None:
            data["fv_d"] = (("vehicle", "particle", "time"), self.fv_d, {"units": "m"})
            data["fv_v"] = (("vehicle", "particle", "time"), self.fv_v, {"units": "m/s"})
        attrs = {k: str(v) for k, v in self.meta.items()}
        return xr.Dataset(data, coords=coords, attrs=attrs | {"time_units": "s after t0"})

    def save(self, path: str | os.PathLike) -> Path:
        """Write :meth:`dataset` to ``path`` atomically (a temporary file beside it, then a rename): netCDF for
        ``.nc`` (h5netcdf), parquet for ``.parquet`` (one row per vehicle, particle and time); returns the path.

        The netCDF file is made in memory and written in one go, so that a full disk is an ``OSError``: HDF5
        writing to a full disk itself ends in a ``RuntimeError`` as it closes the file (and crashed Python).

        Raises:
            ValueError: ``path`` ends in neither (:data:`FILE_SUFFIXES`).
            OSError: the file system refused the write (the earlier file at ``path`` is kept).
        """
        path = Path(path)
        if path.suffix == ".nc":
            data = self.dataset().to_netcdf(engine="h5netcdf")
            atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))
        elif path.suffix == ".parquet":
            table = self.dataset().to_dataframe().reset_index()
            atomic_write(path, lambda tmp: table.to_parquet(tmp, index=False))
        else:
            raise ValueError(f"The 'path' of Forecast.save must end in {' or '.join(FILE_SUFFIXES)}. Got {str(path)!r} instead.")
        return path

    def to_inference_data(self):
        """ArviZ InferenceData: ``posterior_predictive`` d, v, a with dims (chain=1, draw=particle, vehicle, time)."""
        import arviz as az

        move = lambda x: np.moveaxis(x, 1, 0)[None]  # (1, P, B, F)
        return az.from_dict(posterior_predictive={"d": move(self.d), "v": move(self.v), "a": move(self.a)},
                            coords={"vehicle": np.arange(self.n_vehicles), "time": self.times},
                            dims={k: ["vehicle", "time"] for k in ("d", "v", "a")})

    def mean(self, var: str = "d") -> np.ndarray:
        """Mean (B, F) of ``var`` (``d`` m, ``v`` m/s, ``a`` m/s²) over particles."""
        return getattr(self, var).mean(axis=1)

    def quantiles(self, q, var: str = "d") -> np.ndarray:
        """Quantiles ``(len(q), B, F)`` of ``var`` (``d`` m, ``v`` m/s, ``a`` m/s²) over particles; ``q`` in [0, 1]."""
        return np.quantile(getattr(self, var), np.atleast_1d(q), axis=1)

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
        iqr = np.subtract(*np.quantile(x, [0.75, 0.25], axis=1))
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
        """Per particle (B, P): outcome code (1 pass, 0 stop, -1 undecided) and whether a pass ran a red."""
        d, v = self.d, self.v
        F = d.shape[-1]
        past = d <= -_EVENTS.overshoot
        rest = (v < _EVENTS.stop_speed) & ~past
        first_past = np.where(past.any(-1), past.argmax(-1), F)
        first_rest = np.where(rest.any(-1), rest.argmax(-1), F)
        outcome = np.where(first_past < first_rest, 1, np.where(first_rest < first_past, 0, -1))
        phase = self.tl_phase if self.tl_phase.ndim == 3 else np.broadcast_to(self.tl_phase[:, None, :], d.shape)
        crossed = d <= 0.0
        k = np.clip(np.where(crossed.any(-1), crossed.argmax(-1), F - 1), 0, F - 1)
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

    def modes(self) -> pd.DataFrame:
        """Per vehicle: probabilities of pass, stop, undecided and the red-light-violation rate.

        Vehicles already past the line at t0 (``approaching`` False) trivially pass. ``p_stop_bound`` is
        the share of :meth:`stop_bound` particles, ``p_stop + p_undecided``. ``decision_applied`` says
        where the forecaster mixed the modes with its decision model (``meta["decision"]``): there
        ``p_stop_bound`` is the decision model's P(stop) and ``p_stop_rollout`` the rollout's own share
        before the mixing; elsewhere the two are equal.
        """
        outcome, red = self.outcomes()
        p_stop_bound = self._stop_bound(outcome).mean(1)
        decision = self.meta.get("decision", {"applied": np.zeros(self.n_vehicles, bool), "p_stop_rollout": p_stop_bound})
        return pd.DataFrame({"approaching": self.d0 > 0, "p_pass": (outcome == 1).mean(1), "p_stop": (outcome == 0).mean(1),
                             "p_undecided": (outcome == -1).mean(1), "p_stop_bound": p_stop_bound,
                             "red_violation_rate": red.mean(1), "decision_applied": decision["applied"],
                             "p_stop_rollout": decision["p_stop_rollout"]})

    def mode_mean(self, mode: str, var: str = "d") -> np.ndarray:
        """Mean trajectory (B, F) of the particles in ``mode`` (``pass``, ``stop``, ``undecided``); NaN if none."""
        code = {"pass": 1, "stop": 0, "undecided": -1}[mode]
        outcome, _ = self.outcomes()
        x = getattr(self, var)
        w = (outcome == code)[..., None]
        with np.errstate(invalid="ignore"):
            return (x * w).sum(1) / w.sum(1)

    # ------------------------------------------------------------------ plots
    def plot(self, vehicle: int = 0, path=None, truth: tuple[np.ndarray, np.ndarray] | None = None, title: str | None = None,
             by_mode: bool = False, ax=None):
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
                    a.plot(self.times, own.mean(0), color=colors[mode], lw=2, label=f"{mode} (p={modes[f'p_{mode}']:.2f})")
            else:
                for lo, alpha in ((0.025, 0.15), (0.1, 0.25), (0.25, 0.35)):
                    q = np.quantile(x, [lo, 1 - lo], axis=0)
                    a.fill_between(self.times, q[0], q[1], color="tab:blue", alpha=alpha, lw=0,
                                   label=f"{round(100 * (1 - 2 * lo))}% band")
                for mode in ("pass", "stop"):
                    p = modes[f"p_{mode}"]
                    if p > 0:
                        a.plot(self.times, self.mode_mean(mode, var)[vehicle], color=colors[mode], lw=2, label=f"{mode} (p={p:.2f})")
            if truth is not None:
                a.plot(self.times, truth[0 if var == "d" else 1], "k--", lw=1.5, label="observed")
            a.set_ylabel(f"{var}, {unit}")
            a.grid(alpha=0.3)
        axes[0].axhline(0, color="k", lw=0.8)
        axes[0].legend(fontsize=7, loc="best")
        axes[1].set_xlabel("time after t0, s")
        bands = "per mode: 50/90% bands" if by_mode else "50/80/95% bands"
        axes[0].set_title(title or f"vehicle {vehicle}: {self.n_particles} particles, {bands}, signal {self.signal_status[vehicle]}",
                          fontsize=9)
        if ax is None:
            fig.tight_layout()
        if path is not None:
            save_figure(fig, path, dpi=120)
        return fig
