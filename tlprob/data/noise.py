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
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

#: The measured columns and the truth columns they are made from.
MEASURED = {"d": "d_true", "v": "v_true", "a": "a_true", "fv_range": "fv_range_true", "fv_range_rate": "fv_range_rate_true"}


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations (SI units) and reporting resolutions of the measurements."""

    d_sigma: float = 1.0
    v_sigma: float = 0.10
    a_sigma: float = 0.20
    fv_range_sigma: float = 0.30
    fv_range_rate_sigma: float = 0.15
    resolution: float = 0.01

    def sigma(self, quantity: str) -> float:
        """Standard deviation of the measurement ``quantity`` (``d``, ``v``, ``a``, ``fv_range``, ``fv_range_rate``), SI units."""
        return float(getattr(self, f"{quantity}_sigma"))

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields; ``SensorNoise(**d)`` is the inverse."""
        return asdict(self)


def add_sensor_noise(tracks: pd.DataFrame, noise: SensorNoise, rng: np.random.Generator) -> pd.DataFrame:
    """Return ``tracks`` with measured columns ``d, v, a, fv_range, fv_range_rate`` drawn around the truth.

    Args:
        tracks: a table with the ``*_true`` columns of :data:`MEASURED` (``fv_*`` NaN when absent).
        noise: the sensor model.
        rng: the generator every draw comes from (same state, same noise).
    """
    out = tracks.copy()
    n = len(out)
    for measured, truth in MEASURED.items():
        x = out[truth].to_numpy(np.float64) + noise.sigma(measured) * rng.standard_normal(n)
        if measured == "v":
            x = np.maximum(x, 0.0)
        x = np.round(x / noise.resolution) * noise.resolution
        if measured == "fv_range":
            x = np.maximum(x, noise.resolution)
        out[measured] = x
    return out
