"""The SUMO corpus generator: a simulated signalized intersection and its human-like drivers.

* :mod:`~tlprob.data.sumo.network`: the four-arm intersection, built with netconvert.
* :mod:`~tlprob.data.sumo.signal_plan`: fixed-time and actuated two-phase signal programs.
* :mod:`~tlprob.data.sumo.demand`: time-of-day Poisson demand per approach.
* :mod:`~tlprob.data.sumo.drivers`: the heterogeneous driver population, one vType per vehicle.
* :mod:`~tlprob.data.sumo.signal_response`: the drivers' decision at yellow onset and their stops.
* :mod:`~tlprob.data.sumo.simulate`: one run through libsumo, recorded at 10 Hz with its signal timeline.
* :mod:`~tlprob.data.sumo.corpus`: plan, simulate and add sensor noise to whole corpora, reproducibly.
"""
