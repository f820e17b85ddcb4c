"""tlprob: calibrated probabilistic forecasts of human-driven vehicles near signalized intersections.

Implements Oh & Peng, "Impact of Traffic Lights on Trajectory Forecasting of Human-driven Vehicles
Near Signalized Intersections", on top of a SUMO corpus, Kalman tracking and Pyro policy models.

The quick start lives here (loaders, the embedded corpus, tracking, :class:`Forecaster`, the streaming
:class:`ParticleFilter` and :class:`LiveIntersection`); each
subpackage's face holds the rest of its user-facing names: :mod:`tlprob.data` (schema, loaders,
windows, events), :mod:`tlprob.tracking`, :mod:`tlprob.policy`, :mod:`tlprob.inference`
(forecasting, training, scoring), :mod:`tlprob.evaluation` (metrics, baselines, calibration, the
whole evaluation and its report) and :mod:`tlprob.data.sumo` (simulation; ``pip install 'tlprob[sim]'``).

``import tlprob`` itself loads nothing heavy: every name but :class:`DataError` is imported from its
subpackage on first use (so ``tlprob --help`` needs neither pandas nor torch).
"""

from __future__ import annotations

import importlib

from tlprob.errors import DataError

#: The names ``tlprob`` exports and the module each one is imported from on first use.
_EXPORTS = {
    "DEFAULT_GRID": "tlprob.config",
    "TimeGrid": "tlprob.config",
    "Corpus": "tlprob.data",
    "Phase": "tlprob.data",
    "SignalTimeline": "tlprob.data",
    "default_corpus": "tlprob.data",
    "load_corpus": "tlprob.data",
    "load_signals": "tlprob.data",
    "load_tracks": "tlprob.data",
    "OnlineTracker": "tlprob.tracking",
    "TrackerParams": "tlprob.tracking",
    "Forecast": "tlprob.inference",
    "ForecastRequest": "tlprob.inference",
    "Forecaster": "tlprob.inference",
    "LiveIntersection": "tlprob.inference",
    "ParticleFilter": "tlprob.inference",
    "shipped_fingerprints": "tlprob.provenance",
}


def _lazy_exports(package: str, exports: dict[str, str]):
    """PEP 562 ``__getattr__`` and ``__dir__`` for ``package``: a name of ``exports`` is imported from its
    module (``exports[name]``) on first access and then kept as an attribute of the package."""
    module = importlib.import_module(package)

    def __getattr__(name: str):
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(exports[name]), name)
        setattr(module, name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(module)) | set(exports))

    return __getattr__, __dir__


_getattr, __dir__ = _lazy_exports(__name__, _EXPORTS)


def __getattr__(name: str):
    """The exports of ``_EXPORTS``, imported on first use, and ``__version__``, the installed
    distribution's version (``importlib.metadata``: one source, ``pyproject.toml``)."""
    if name == "__version__":
        from importlib.metadata import version

        return version("tlprob")
    return _getattr(name)


__all__ = [
    "Corpus",
    "DEFAULT_GRID",
    "DataError",
    "Forecast",
    "ForecastRequest",
    "Forecaster",
    "LiveIntersection",
    "OnlineTracker",
    "ParticleFilter",
    "Phase",
    "SignalTimeline",
    "TimeGrid",
    "TrackerParams",
    "default_corpus",
    "load_corpus",
    "load_signals",
    "load_tracks",
    "shipped_fingerprints",
]
