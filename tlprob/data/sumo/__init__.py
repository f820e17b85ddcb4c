"""The SUMO corpus generator: a simulated signalized intersection and its human-like drivers.

* :mod:`~tlprob.data.sumo.family`: the family of intersections (:class:`Site`, :class:`FamilySpec`).
* :mod:`~tlprob.data.sumo.network`: the four-arm intersection, built with netconvert.
* :mod:`~tlprob.data.sumo.signal_plan`: fixed-time and actuated two-phase signal programs.
* :mod:`~tlprob.data.sumo.demand`: time-of-day Poisson demand per approach.
* :mod:`~tlprob.data.sumo.drivers`: the heterogeneous driver population, one vType per vehicle.
* :mod:`~tlprob.data.sumo.signal_response`: the drivers' decision at yellow onset and their stops.
* :mod:`~tlprob.data.sumo.simulate`: one run through libsumo, recorded at 10 Hz with its signal timeline.
* :mod:`~tlprob.data.sumo.corpus`: plan, simulate and add sensor noise to whole corpora, reproducibly.

Simulating needs SUMO, the ``sim`` extra (``pip install 'tlprob[sim]'``). This package imports without
it, as does the rest of tlprob; the modules that drive SUMO raise :class:`SumoNotInstalled` (a
``ModuleNotFoundError``) saying how to install it. The exports below are imported on first use.
"""

from __future__ import annotations

import importlib

from tlprob import _lazy_exports

#: The message of :class:`SumoNotInstalled`.
INSTALL_HINT = "SUMO is not installed: pip install 'tlprob[sim]'"


class SumoNotInstalled(ModuleNotFoundError):
    """A SUMO module (of eclipse-sumo, libsumo, sumolib: the ``sim`` extra) is not installed; the message,
    :data:`INSTALL_HINT`, says how to install it, ``name`` which module is missing."""


def import_sumo(name: str):
    """The SUMO module ``name`` (``sumo``, ``sumolib`` or ``libsumo``), imported.

    Raises:
        SumoNotInstalled: ``name`` is not installed (a module that ``name`` itself imports and lacks
            raises its own ``ModuleNotFoundError``).
    """
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name != name:
            raise
        raise SumoNotInstalled(INSTALL_HINT, name=name) from None


__getattr__, __dir__ = _lazy_exports(
    __name__,
    {
        "CorpusSpec": "tlprob.data.sumo.corpus",
        "FamilySpec": "tlprob.data.sumo.family",
        "Site": "tlprob.data.sumo.family",
        "draw_sites": "tlprob.data.sumo.family",
        "IntersectionSpec": "tlprob.data.sumo.network",
        "generate_corpus": "tlprob.data.sumo.corpus",
        "plan_runs": "tlprob.data.sumo.corpus",
        "regenerate_run": "tlprob.data.sumo.corpus",
        "RunSpec": "tlprob.data.sumo.simulate",
        "SimulationConfig": "tlprob.data.sumo.simulate",
        "simulate_run": "tlprob.data.sumo.simulate",
        "simulate_runs": "tlprob.data.sumo.simulate",
    },
)

__all__ = [
    "CorpusSpec",
    "FamilySpec",
    "INSTALL_HINT",
    "IntersectionSpec",
    "RunSpec",
    "SimulationConfig",
    "Site",
    "SumoNotInstalled",
    "draw_sites",
    "generate_corpus",
    "import_sumo",
    "plan_runs",
    "regenerate_run",
    "simulate_run",
    "simulate_runs",
]
