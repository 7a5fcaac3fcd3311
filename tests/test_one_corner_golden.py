"""A one-corner configuration publishes what its golden file holds.

The golden file holds, every 50th period, what the default (one-corner) configuration
publishes when it plays back 6 s of the paper scenario's frames (realistic noise): xi, its
band, mu and the flags. Any change to the core, the receive path or the one-corner pipeline
that moves a published value shows here. Regenerate it only for a change that is meant to
move the results, and say so in the commit:

    GOLDEN_UPDATE=1 python -m pytest tests/test_one_corner_golden.py
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import can
import pytest

from estimator_svc.apps.playback import periods_of, replay
from estimator_svc.runtime import config as cfg_mod
from sim_ecu.ecu import EcuConfig, SimulatedEcu, cached_truth
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario

GOLDEN = Path(__file__).parent / "data" / "one_corner_paper_golden.json"
EVERY = 50
FIELDS = ("xi", "xi_lo", "xi_hi", "mu", "valid", "observable", "surface")
START_S = 1_700_000_000.0


def _published(tmp_path: Path) -> list[dict[str, float]]:
    sc = get_scenario("paper")
    ecu = SimulatedEcu(
        EcuConfig(sc, default_sensors(NoiseModel.REALISTIC), duration_s=6.0), cached_truth(sc)
    )
    log = tmp_path / "paper.log"
    with can.CanutilsLogWriter(str(log), channel="can0") as w:
        for t, _, name in ecu.schedule():
            msg = ecu.frame(name, t)
            msg.timestamp = START_S + t
            w.on_message_received(msg)
    cfg = cfg_mod.load(overrides={"bus": {"interface": "virtual"}})
    records = replay(cfg, periods_of(log, cfg.loop.period_s))
    return [{f: float(getattr(r, f)) for f in FIELDS} for r in records[EVERY - 1 :: EVERY]]


def test_one_corner_results_are_unchanged(tmp_path: Path) -> None:
    now = _published(tmp_path)
    if os.environ.get("GOLDEN_UPDATE") == "1":
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(json.dumps(now, indent=1) + "\n")
    golden = json.loads(GOLDEN.read_text())
    assert len(now) == len(golden)
    for k, (a, b) in enumerate(zip(now, golden, strict=True)):
        for f in FIELDS:
            x, y = a[f], b[f]
            if math.isnan(y):
                assert math.isnan(x), (k, f)
            else:
                # The same arithmetic in the same order: only a different numpy or CPU
                # (fused multiply-add, summation order) may move the last digits.
                assert x == pytest.approx(y, rel=1e-7, abs=1e-9), (k, f)
