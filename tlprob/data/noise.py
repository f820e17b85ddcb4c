"""Sensor noise of a connected vehicle's data logger, added on top of simulated truth.

The model (white Gaussian errors, independent per sample and channel, values reported at a fixed
resolution as loggers do):

=================  ==============================  =======  ==========
measurement        sensor                          sigma    resolution
=================  ==============================  =======  ==========
d                  GPS position along the path     1.0 m    0.01 m
v                  GPS Doppler speed (magnitude)   0.10 m/s 0.01 m/s
a                  IMU longitudinal acceleration   0.20 m/s² 0.01 m/s²
fv_range           radar range                     0.30 m   0.01 m
fv_range_rate      radar range rate                0.15 m/s 0.01 m/s
=================  ==============================  =======  ==========

Speed is a magnitude, so a measured speed is ``max(0, v + e)``: standing vehicles read small
positive speeds half the time, as real GPS receivers do. Radar range stays > 0.

Real GPS positions also drift slowly (multipath, atmosphere): with ``d_bias_sigma > 0`` each trip's
position carries a first-order Gauss-Markov bias of that stationary standard deviation (m) and
correlation time ``d_bias_tau`` (s), started from its stationary distribution, on top of the white
error (the tracker's matching state: ``TrackerParams.gps_bias_sigma``).

Loggers also drop out: with ``dropout_rate > 0`` each trip loses, at that many per second of its
duration (Poisson), a stretch of ``dropout_length`` seconds (uniform) of samples, truth included (nothing
was logged). A window never spans a dropout longer than :attr:`tlprob.data.WindowSpec.max_gap`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

#: The measured columns and the truth columns they are made from.
MEASURED = {
    "d": "d_true",
    "v": "v_true",
    "a": "a_true",
    "fv_range": "fv_range_true",
    "fv_range_rate": "fv_range_rate_true",
}


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations (SI units) and reporting resolutions of the measurements."""

    d_sigma: float = 1.0
    v_sigma: float = 0.10
    a_sigma: float = 0.20
    fv_range_sigma: float = 0.30
    fv_range_rate_sigma: float = 0.15
    resolution: float = 0.01
    d_bias_sigma: float = 0.0
    d_bias_tau: float = 20.0
    dropout_rate: float = 0.0
    dropout_length: tuple[float, float] = (0.3, 1.5)

    def __post_init__(self) -> None:
        low, high = self.dropout_length
        if not (np.isfinite(self.dropout_rate) and self.dropout_rate >= 0 and 0 < low <= high < np.inf):
            raise ValueError(
                f"The dropouts of SensorNoise must have dropout_rate >= 0 and 0 < dropout_length[0] <= "
                f"dropout_length[1]. Got {self.dropout_rate!r}, {self.dropout_length!r} instead."
            )
        if not (
            np.isfinite(self.d_bias_sigma)
            and self.d_bias_sigma >= 0
            and np.isfinite(self.d_bias_tau)
            and self.d_bias_tau > 0
        ):
            raise ValueError(
                f"The GPS bias of SensorNoise must have d_bias_sigma >= 0 and d_bias_tau > 0. "
                f"Got {self.d_bias_sigma!r}, {self.d_bias_tau!r} instead."
            )

    def sigma(self, quantity: str) -> float:
        """Standard deviation, SI units, of the measurement ``quantity``: ``d``, ``v``, ``a``, ``fv_range`` or
        ``fv_range_rate``."""
        return float(getattr(self, f"{quantity}_sigma"))

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields; inverse of :meth:`from_dict`."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SensorNoise:
        """Rebuild the model from :meth:`to_dict` output (the JSON list of ``dropout_length`` as a tuple)."""
        from tlprob.data.io import json_tuples

        return cls(**json_tuples(d))


def add_sensor_noise(tracks: pd.DataFrame, noise: SensorNoise, rng: np.random.Generator) -> pd.DataFrame:
    """Return ``tracks`` with measured columns ``d, v, a, fv_range, fv_range_rate`` drawn around the truth.

    Args:
        tracks: a table with the ``*_true`` columns of :data:`MEASURED` (``fv_*`` NaN when absent), and
            ``trip_id`` and ``time`` (s) where ``noise`` has a GPS bias.
        noise: the sensor model.
        rng: the generator every draw comes from (same state, same noise; the bias and then the
            dropouts are drawn last, so the white errors are those of the same noise without them).

    Returns:
        The noisy table, less the rows lost in dropouts.
    """
    out = tracks.copy()
    n = len(out)
    values = {
        measured: out[truth].to_numpy(np.float64) + noise.sigma(measured) * rng.standard_normal(n)
        for measured, truth in MEASURED.items()
    }
    if noise.d_bias_sigma > 0:
        values["d"] = values["d"] + gauss_markov(
            out["trip_id"].to_numpy(), out["time"].to_numpy(float), noise.d_bias_sigma, noise.d_bias_tau, rng
        )
    for measured, x in values.items():
        if measured == "v":
            x = np.maximum(x, 0.0)
        x = np.round(x / noise.resolution) * noise.resolution
        if measured == "fv_range":
            x = np.maximum(x, noise.resolution)
        out[measured] = x
    if noise.dropout_rate > 0:
        lost = dropouts(out["trip_id"].to_numpy(), out["time"].to_numpy(float), noise, rng)
        out = out[~lost].reset_index(drop=True)
    return out


def dropouts(trip_id: np.ndarray, time: np.ndarray, noise: SensorNoise, rng: np.random.Generator) -> np.ndarray:
    """(n,) bool, the samples lost in logger dropouts: per trip, Poisson(``dropout_rate`` x its duration)
    stretches starting uniformly within the trip, each ``dropout_length`` seconds long (uniform)."""
    lost = np.zeros(len(time), dtype=bool)
    for rows in pd.Series(np.arange(len(time))).groupby(trip_id, sort=False).indices.values():
        t = time[rows]
        t0, t1 = t.min(), t.max()
        starts = rng.uniform(t0, t1, rng.poisson(noise.dropout_rate * (t1 - t0)))
        for start, length in zip(starts, rng.uniform(*noise.dropout_length, len(starts))):
            lost[rows[(t >= start) & (t < start + length)]] = True
    return lost


def gauss_markov(
    trip_id: np.ndarray, time: np.ndarray, sigma: float, tau: float, rng: np.random.Generator
) -> np.ndarray:
    """(n,) a first-order Gauss-Markov process per trip: stationary std ``sigma``, correlation time
    ``tau`` (s), exact for any step, ``b_k = f_k b_{k-1} + sigma·sqrt(1 - f_k²)·e_k`` with
    ``f_k = exp(-(t_k - t_{k-1}) / tau)``, each trip started from N(0, sigma²)."""
    from scipy.signal import lfilter

    eps = rng.standard_normal(len(time))
    out = np.empty(len(time))
    for rows in pd.Series(np.arange(len(time))).groupby(trip_id, sort=False).indices.values():
        rows = rows[np.argsort(time[rows], kind="stable")]
        f = np.exp(-np.diff(time[rows]) / tau)
        drive = sigma * eps[rows] * np.sqrt(1.0 - np.r_[0.0, f] ** 2)
        if f.size == 0 or np.allclose(f, f[0], rtol=0, atol=1e-12):  # a regular step: one linear filter
            out[rows] = lfilter([1.0], [1.0, -(f[0] if f.size else 0.0)], drive)
        else:
            b = drive.copy()
            for k in range(1, len(b)):
                b[k] += f[k - 1] * b[k - 1]
            out[rows] = b
    return out
