"""Standard CAN logs: the service records its received frames as blf, asc or candump beside
its MCAP, and `export` writes an MCAP's frames as one; each plays back to the same estimates."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from estimator_svc.adapters.mcap_log import can_log_of
from estimator_svc.apps import cli
from estimator_svc.apps.playback import periods_from_frames, periods_of, received_frames, replay
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import TickRecord

from .conftest import record_service


def _same(a: list[TickRecord], b: list[TickRecord]) -> bool:
    """Equal record for record, field for field (NaN equal to NaN: no estimate yet)."""

    def eq(x: object, y: object) -> bool:
        both_nan = isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y)
        return x == y or both_nan

    return len(a) == len(b) and all(
        all(eq(x, y) for x, y in zip(r, s, strict=True)) for r, s in zip(a, b, strict=True)
    )


def _record(tmp: Path, fmt: str) -> tuple[cfg_mod.ServiceConfig, Path]:
    """1.5 s of the paper drive through the service in real time, logging with ``fmt``."""
    cfg, mcap = record_service({"directory": str(tmp), "can_format": fmt}, 1.5)
    assert isinstance(cfg, cfg_mod.ServiceConfig) and isinstance(mcap, Path)
    return cfg, mcap


@pytest.mark.parametrize(("fmt", "export"), [("candump", "log"), ("blf", "blf"), ("asc", "asc")])
def test_recorded_and_exported_logs_play_back_as_the_mcaps_frames(
    tmp_path: Path, fmt: str, export: str
) -> None:
    cfg, mcap = _record(tmp_path / "logs", fmt)
    recorded = can_log_of(mcap, fmt)
    assert recorded.is_file() and recorded.stem == mcap.stem  # beside it, the same name
    # What a CAN log holds is the frames and their receive times; playback cuts it into
    # periods on those times (to the microsecond: candump's and ASC's resolution). The
    # MCAP's own frames, cut the same way, are the reference.
    period = cfg.loop.period_s
    reference = replay(cfg, periods_from_frames(received_frames(mcap), period))
    assert len(reference) > 1000 and any(r.valid for r in reference)
    assert _same(replay(cfg, periods_of(recorded, period)), reference)
    out = tmp_path / f"exported.{export}"
    assert cli.main(["export", str(mcap), "--format", export, "--out", str(out)]) == 0
    assert _same(replay(cfg, periods_of(out, period)), reference)
    # Again over it: refused, the file left as it is.
    before = out.read_bytes()
    assert cli.main(["export", str(mcap), "--format", export, "--out", str(out)]) == 2
    assert out.read_bytes() == before


def test_export_refuses_what_it_cannot_do(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("not an MCAP")
    assert cli.main(["export", str(text), "--format", "blf"]) == 2
    assert cli.main(["export", str(tmp_path / "none.mcap"), "--format", "asc"]) == 2
    assert cli.main(["export", str(text), "--format", "blf", "--out", str(tmp_path / "x.asc")]) == 2
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == 3 and all(e.startswith("estimator-svc export: ") for e in errors)
    assert not (tmp_path / "notes.blf").exists()
