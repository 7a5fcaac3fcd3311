"""The friction in VSS terms: the conversion, the overlay, and the values a separate
subscriber process receives on KUKSA's keys against the CAN frames sent in the same run."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cantools
import pytest
import yaml

from estimator_svc.adapters import vss
from estimator_svc.adapters.zenoh_out import ZenohOutput
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service

from .test_service import ScriptedBus
from .test_zenoh import _free_port, drive_paper

ROOT = Path(__file__).resolve().parents[1]
SUBSCRIBER = Path(__file__).with_name("vss_subscriber.py")


def test_xi_converts_to_friction_relative_to_dry_asphalt() -> None:
    # The paper's surfaces: dry (xi 1) is 100%, wet (2.5) 40%, snow (4) 25%; grippier than
    # dry reads 100, the most.
    assert vss.percent(1.0) == 100.0
    assert vss.percent(2.5) == pytest.approx(40.0)
    assert vss.percent(4.0) == pytest.approx(25.0)
    assert vss.percent(0.8) == 100.0
    assert math.isnan(vss.percent(math.nan)) and math.isnan(vss.percent(0.0))
    # Friction falls as xi rises: the band's upper end is the lower bound.
    most, lower, upper = vss.road_friction(2.5, 2.0, 3.2)
    assert lower == pytest.approx(100 / 3.2) and upper == pytest.approx(50.0)
    assert lower < most < upper
    assert vss.key(f"{vss.ESC_BRANCH}.MostProbable") == "Vehicle/ADAS/ESC/RoadFriction/MostProbable"


def test_the_overlay_defines_every_per_wheel_signal_published() -> None:
    spec = yaml.safe_load((ROOT / "vss" / "friction-estimator.vspec").read_text())
    for branch in vss.CORNER_BRANCHES.values():
        # The overlay is written on the instance-free node; VSS expands Row1/Row2, Left/Right.
        node = branch.replace(".Row1", "").replace(".Row2", "")
        node = node.replace(".Left", "").replace(".Right", "")
        assert spec[node]["type"] == "branch"
        for leaf in vss.LEAVES:
            sig = spec[f"{node}.{leaf}"]
            assert (sig["datatype"], sig["type"], sig["unit"]) == ("float", "sensor", "percent")
            assert (sig["min"], sig["max"]) == (0, 100) and sig["description"]


def test_a_subscriber_process_gets_the_vss_friction_of_every_valid_can_frame() -> None:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    cfg = cfg_mod.load(
        overrides={
            "zenoh": {"enabled": True, "listen": [endpoint], "vss_period_ms": 0},
            "loop": {"output_worker": "thread"},
        }
    )
    bus = ScriptedBus()
    svc = Service(cfg, bus=bus)
    svc.open()
    sub = subprocess.Popen(
        [sys.executable, str(SUBSCRIBER), endpoint],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert sub.stdout is not None and sub.stdout.readline().strip() == "ready"
        assert isinstance(svc.zenoh, ZenohOutput)
        pubs = svc.zenoh._pubs
        keys = [k for ks in svc.zenoh.vss_keys.values() for k in ks]
        # Every VSS key's publisher sees the subscriber before the first estimate.
        drive_paper(svc, bus, 1500, lambda: all(pubs[k].matching_status.matching for k in keys))
    finally:
        svc.close()  # the publisher thread flushes what it holds
        out, _ = sub.communicate("done\n", timeout=60)
    samples = json.loads(out.strip().splitlines()[-1])
    db = cantools.database.load_file(str(ROOT / "dbc" / "friction_estimator.dbc"))
    frames = [
        db.decode_message(m.arbitration_id, m.data)
        for m in bus.sent
        if m.arbitration_id == db.get_message_by_name("FrictionEstimate").frame_id
    ]
    valid = [f for f in frames if f["FrictionValid"] == 1]
    assert len(valid) > 500  # snow converges in a fraction of a second (paper scenario)
    for branch in (vss.CORNER_BRANCHES["FL"], vss.ESC_BRANCH):  # one corner: both the same
        keys = [vss.key(f"{branch}.{leaf}") for leaf in vss.LEAVES]
        got = {k: [s for s in samples if s[0] == k] for k in keys}
        # Every valid estimate, in order, once on each key (vss_period_ms = 0), as text with
        # KUKSA's currentValue attachment; invalid ones not at all.
        assert [len(v) for v in got.values()] == [len(valid)] * 3, branch
        assert all(s[2] == "text/plain" and s[3] == "currentValue" for v in got.values() for s in v)
        for frame, most, lower, upper in zip(valid, *got.values(), strict=True):
            m, lo, hi = (float(s[1]) for s in (most, lower, upper))
            assert lo <= m <= hi <= 100.0
            # Against the frame's xi (0.001 a bit) and band half-width (0.01 a bit): the
            # VSS values are made from the unrounded ones, so they agree to half a bit.
            assert 100.0 / m == pytest.approx(frame["FrictionXi"], abs=0.0005 + 1e-9)
            half = 0.5 * (100.0 / lo - 100.0 / hi)
            assert half == pytest.approx(frame["FrictionXiBand"], abs=0.005 + 1e-9)
