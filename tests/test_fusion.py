"""A real car: the shipped Ford Fusion clips play back with nothing unphysical anywhere."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
from mcap.reader import make_reader

from estimator_svc.apps.playback import play_one
from estimator_svc.runtime import config as cfg_mod

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "ford-fusion-2017"
CONFIG = ROOT / "config" / "ford-fusion-2017.toml"
CLIPS = sorted(p.name for p in DATA.glob("*.log"))


def _physical(xi: float, lo: float, hi: float, mu: float) -> bool:
    """xi > 0, mu in (0, 2], a band with its low end at or below its high end. (NaN: nothing
    published yet, which is not a value.)"""
    if math.isnan(xi):
        return math.isnan(mu)
    return xi > 0.0 and 0.0 < mu <= 2.0 and lo <= xi <= hi


def test_the_shipped_clips_are_there_with_their_licences() -> None:
    assert len(CLIPS) == 7
    assert (DATA / "LICENSE-logs.txt").is_file() and (DATA / "LICENSE-dbc.txt").is_file()


@pytest.mark.parametrize("clip", CLIPS)
def test_a_clip_plays_back_with_no_unphysical_value(clip: str, tmp_path: Path) -> None:
    cfg = cfg_mod.load(CONFIG)
    out = tmp_path / "out"
    summary = play_one(DATA / clip, cfg, out)
    assert summary["periods"] > 0
    with (out / "estimates.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {r["corner"] for r in rows} == {"FL", "FR", "RL", "RR"}
    for r in rows:
        xi, lo, hi, mu = (float(r[k]) for k in ("xi", "xi_lo", "xi_hi", "mu"))
        assert _physical(xi, lo, hi, mu), r
    with (out / "results.mcap").open("rb") as f:
        for _, _, msg in make_reader(f).iter_messages():
            d = json.loads(msg.data)
            vals = [math.nan if d[k] is None else d[k] for k in ("xi", "xi_lo", "xi_hi", "mu")]
            assert _physical(*vals), d
    # Where valid, the front wheels agree within their bands, at the same instants.
    by_t: dict[str, dict[str, dict[str, str]]] = {}
    for r in rows:
        by_t.setdefault(r["t_s"], {})[r["corner"]] = r
    for corners in by_t.values():
        fl, fr = corners["FL"], corners["FR"]
        if fl["valid"] == "1" and fr["valid"] == "1":
            assert float(fl["xi_lo"]) <= float(fr["xi_hi"]) and float(fr["xi_lo"]) <= float(
                fl["xi_hi"]
            ), (fl, fr)
