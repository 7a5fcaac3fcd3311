"""The ground truth of a real-time run, as CSV or MCAP, for scoring the estimator.

A one-corner run's truth goes to `TRUTH_TOPIC`, a whole car's (per corner) to
`CAR_TRUTH_TOPIC`, so a reader of one never mistakes the other for it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Protocol

import numpy as np

from estimator_svc.files import atomic_path

TRUTH_TOPIC = "/sim_ecu/truth"
TRUTH_SCHEMA = "friction_estimator.SimTruth"
CAR_TRUTH_TOPIC = "/sim_ecu/car_truth"
CAR_TRUTH_SCHEMA = "friction_estimator.SimCarTruth"


class TruthSource(Protocol):
    """What a simulated ECU offers a truth log."""

    truth_topic: str
    truth_schema: str

    @property
    def truth_fields(self) -> tuple[str, ...]: ...

    def truth_rows(self) -> np.ndarray: ...

    def truth_metadata(self) -> dict[str, str]: ...


def write_truth(path: Path, ecu: TruthSource) -> None:
    """Write the truth rows of a run; the suffix picks the format (.mcap, else CSV)."""
    rows = ecu.truth_rows()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        if path.suffix == ".mcap":
            _write_mcap(tmp, rows, ecu)
        else:
            np.savetxt(
                tmp, rows, delimiter=",", header=",".join(ecu.truth_fields), comments="", fmt="%.9g"
            )


def _write_mcap(path: Path, rows: np.ndarray, ecu: TruthSource) -> None:
    from mcap.writer import CompressionType, Writer

    names = ecu.truth_fields
    schema = {
        "type": "object",
        "title": ecu.truth_schema,
        "properties": {name: {"type": "number"} for name in names},
    }
    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="sim-ecu")
        sid = w.register_schema(ecu.truth_schema, "jsonschema", json.dumps(schema).encode())
        cid = w.register_channel(ecu.truth_topic, "json", sid)
        w.add_metadata("sim_ecu", ecu.truth_metadata())
        t_wall = names.index("t_wall_s")
        for row in rows:
            t_ns = int(round(row[t_wall] * 1e9))
            payload = json.dumps(dict(zip(names, map(float, row), strict=True)))
            w.add_message(cid, log_time=t_ns, data=payload.encode(), publish_time=t_ns)
        w.finish()
