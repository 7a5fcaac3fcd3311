"""The ground truth of a real-time run, as CSV or MCAP, for scoring the estimator."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .ecu import TRUTH_FIELDS, SimulatedEcu

TRUTH_TOPIC = "/sim_ecu/truth"
TRUTH_SCHEMA = "friction_estimator.SimTruth"


def write_truth(path: Path, ecu: SimulatedEcu) -> None:
    """Write the truth rows of a run; the suffix picks the format (.mcap, else CSV)."""
    rows = ecu.truth_rows()
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".mcap":
        _write_mcap(path, rows, ecu)
        return
    np.savetxt(path, rows, delimiter=",", header=",".join(TRUTH_FIELDS), comments="", fmt="%.9g")


def _write_mcap(path: Path, rows: np.ndarray, ecu: SimulatedEcu) -> None:
    from mcap.writer import CompressionType, Writer

    schema = {
        "type": "object",
        "title": TRUTH_SCHEMA,
        "properties": {name: {"type": "number"} for name in TRUTH_FIELDS},
    }
    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="sim-ecu")
        sid = w.register_schema(TRUTH_SCHEMA, "jsonschema", json.dumps(schema).encode())
        cid = w.register_channel(TRUTH_TOPIC, "json", sid)
        w.add_metadata(
            "sim_ecu",
            {
                "scenario": ecu.cfg.scenario.name,
                "corner": ecu.cfg.corner,
                "noise": ecu.cfg.sensors.model.value,
                "seed": str(ecu.cfg.sensors.seed),
                "t0_wall_ns": str(ecu.t0_wall_ns),
                "t0_monotonic_ns": str(ecu.t0_mono_ns),
            },
        )
        for row in rows:
            t_ns = int(round(row[1] * 1e9))
            payload = json.dumps(dict(zip(TRUTH_FIELDS, map(float, row), strict=True)))
            w.add_message(cid, log_time=t_ns, data=payload.encode(), publish_time=t_ns)
        w.finish()
