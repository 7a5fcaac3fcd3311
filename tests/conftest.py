"""Shared fixtures: plant trajectories are expensive, so each is computed once per session."""

from __future__ import annotations

import functools
import os

import pytest

from sim_ecu.ecu import SAMPLE_RATE_HZ, cached_truth
from sim_ecu.scenarios import Truth, get_scenario, run_plant

# The HIL suite needs a real vcan link: tests/hil/test_hil_vcan.py runs it (inside
# user-mode-linux where the host has none) with HIL_INSIDE=1.
collect_ignore = [] if os.environ.get("HIL_INSIDE") == "1" else ["hil/inside"]


@functools.cache
def truth_of(name: str, rate_hz: float) -> Truth:
    """Plant trajectory of a built-in scenario, sampled at rate_hz (cached; at the ECU's
    rate also on disk, where the simulated ECU finds it)."""
    if rate_hz == SAMPLE_RATE_HZ:
        return cached_truth(get_scenario(name))
    return run_plant(get_scenario(name), rate_hz)


@pytest.fixture(scope="session")
def paper_truth_1khz() -> Truth:
    return truth_of("paper", 1000.0)
