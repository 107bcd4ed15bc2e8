"""Recovery from each of BROAD's disturbance kinds on the simulated handheld IMU (sim_handheld).

The bounds are those a good filter meets: VQF 2.1 with its defaults (peers plugin) meets every one, on
seeds 1 to 5, with a margin (measured with ``python -m tests.sim.handheld_scenarios vqf,mekf``; VQF's
worst values over those seeds: attached_short inclination 0.51, heading during 7.02, heading after 0.45;
attached_long inclination 0.56, heading after 0.66; stationary inclination 0.56, heading during 3.64,
heading after 0.81; taps_vibration inclination during the taps 0.96, heading during them 0.97,
inclination during the vibration 0.54, heading after 0.57). The checks run here on seed 1 for VQF (so that a
bound never drifts into one only the tested filter meets) and for today's ``mekf``; where mekf fails,
the test is ``xfail(strict=True)`` with the reason, so that an improved filter flips it.
"""

from __future__ import annotations

from functools import cache

import pytest

from fusionkit.plugins import Registry

from .handheld_scenarios import CHECKS, run_scenario, worst

pytestmark = pytest.mark.slow

# (scenario, quantity, start) -> reason, for checks today's mekf misses (none since the reference returns
# to the learnt earth field as soon as the recent field matches it again: attached_long heading after 180 s
# went from 4.9 to 1.4 deg, seed 1, 2026-12-16)
MEKF_FAILS: dict[tuple[str, str, float], str] = {}


@cache
def errors(scenario: str, estimator: str):
    return run_scenario(scenario, (estimator,), seed=1)[estimator]


def _cases(estimator: str):
    for scenario, checks in CHECKS.items():
        for quantity, start, end, bound in checks:
            marks = []
            reason = MEKF_FAILS.get((scenario, quantity, start)) if estimator == "mekf" else None
            if reason:
                marks.append(pytest.mark.xfail(strict=True, reason=reason))
            yield pytest.param(
                scenario, quantity, start, end, bound, marks=marks, id=f"{scenario}-{quantity}-{start:g}-{end:g}"
            )


def _check(estimator, scenario, quantity, start, end, bound):
    got = worst(errors(scenario, estimator), quantity, start, end)
    assert got <= bound, (
        f"{estimator} on {scenario}: {quantity} error up to {got:.2f} deg in [{start:g}, {end:g}) s > {bound:g}"
    )


@pytest.mark.parametrize("scenario, quantity, start, end, bound", list(_cases("mekf")))
def test_mekf_recovers(scenario, quantity, start, end, bound):
    _check("mekf", scenario, quantity, start, end, bound)


@pytest.mark.parametrize("scenario, quantity, start, end, bound", list(_cases("vqf")))
def test_the_bounds_are_fair_vqf_meets_them(scenario, quantity, start, end, bound):
    if "vqf" not in Registry.load().plugins:
        pytest.skip("the fusionkit-peers plugin (vqf) is not installed: `make test` installs it")
    _check("vqf", scenario, quantity, start, end, bound)
