"""The family of intersections: ITE timings, sites drawn apart, driver mixes, and sites round-tripped."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tlprob.data.sumo.corpus import CorpusSpec, plan_runs
from tlprob.data.sumo.drivers import DriverPopulation
from tlprob.data.sumo.family import (
    DRIVER_MIXES,
    FamilySpec,
    Site,
    differences,
    draw_sites,
    ite_all_red,
    ite_yellow,
)


def test_ite_timings_by_hand():
    # 50 km/h = 13.89 m/s: 1 + 13.89 / 6.1 = 3.28 -> 3.3 s; 70 km/h: 1 + 19.44 / 6.1 = 4.19 -> 4.2 s
    assert ite_yellow(50 / 3.6) == 3.3 and ite_yellow(70 / 3.6) == 4.2
    assert ite_yellow(20 / 3.6) == 3.0 and ite_yellow(110 / 3.6) == 5.0  # held within 3-5 s
    # (20.8 + 6.1) / 13.89 = 1.94 -> 2.0 s; wide and slow: held at 2.5 s
    assert ite_all_red(50 / 3.6, 20.8) == 2.0 and ite_all_red(30 / 3.6, 40.0) == 2.5


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 14))
def test_every_two_sites_differ_and_the_draw_is_reproducible(seed, n):
    spec = FamilySpec()
    sites = draw_sites(spec, n, np.random.default_rng(seed))
    assert sites == draw_sites(spec, n, np.random.default_rng(seed))
    assert [s.site_id for s in sites] == list(range(n))
    for i, a in enumerate(sites):
        assert a.intersection.lanes in spec.lanes and round(a.intersection.speed_limit * 3.6) in spec.speed_limits_kmh
        assert 3.0 <= a.plan.yellow <= 5.0 and 1.0 <= a.plan.all_red <= 2.5 and a.plan.cycle in spec.cycles
        for b in sites[i + 1 :]:
            assert differences(a, b) >= spec.min_differences
    more = draw_sites(spec, 3, np.random.default_rng(seed + 1), avoid=tuple(sites), first_id=100)
    assert all(differences(m, s) >= spec.min_differences for m in more for s in sites)


def test_a_family_too_narrow_for_its_sites_says_so():
    narrow = FamilySpec(
        lanes=(2,),
        speed_limits_kmh=(50.0,),
        yellow_speeds=("limit",),
        driver_mixes=("typical",),
        driver_mix_shares=(1.0,),
    )
    with pytest.raises(ValueError, match="too narrow for 3 sites"):
        draw_sites(narrow, 3, np.random.default_rng(0))


def test_driver_mixes_shift_the_population():
    base = DriverPopulation()
    calm, assertive = (Site(0, driver_mix=m).population(base) for m in ("calm", "assertive"))
    assert calm.speed_excess[0] < base.speed_excess[0] < assertive.speed_excess[0]
    assert calm.stop_tts[0] > base.stop_tts[0] > assertive.stop_tts[0]
    assert calm.red_runner_share < base.red_runner_share < assertive.red_runner_share
    assert Site(0).population(base) == base and set(DRIVER_MIXES) == {"calm", "typical", "assertive"}
    with pytest.raises(ValueError, match="driver_mix"):
        Site(0, driver_mix="reckless")


def test_sites_and_runs_round_trip_through_json():
    spec = CorpusSpec(n_runs=5, n_sites=3)
    runs = plan_runs(spec)
    assert [r.site.site_id for r in runs] == [0, 1, 2, 0, 1]
    back = CorpusSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert back == spec and back.sites() == spec.sites()
    site = runs[0].site
    assert Site.from_dict(json.loads(json.dumps(site.to_dict()))) == site
