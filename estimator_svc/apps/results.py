"""Playback's results, written as they come: ``estimates.csv`` and ``results.mcap`` row by row,
the summary's statistics and the report's trace kept in a size that does not grow with the
drive. A long recording plays in bounded memory.

`ResultSink` takes the rows of each period; its files are written under temporary names and
renamed into place only by `ResultSink.finish`, so a failed or abandoned input leaves nothing
half-written behind.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from estimator_svc.core.recovery import SurfaceClass
from estimator_svc.files import part_name
from estimator_svc.runtime.service import TickRecord

CSV_HEADER = (
    "t_s",
    "corner",
    "v_mps",
    "wr_radps",
    "tb_nm",
    "xi",
    "xi_lo",
    "xi_hi",
    "mu",
    "valid",
    "observable",
    "surface",
    "state",
    "v_sigma_mps",
)


def csv_row(r: TickRecord) -> list[object]:
    """One record as a row of ``estimates.csv`` (nine significant digits)."""
    return [
        f"{r.t_s:.6f}",
        r.corner,
        f"{r.v_mps:.9g}",
        f"{r.wr_radps:.9g}",
        f"{r.tb_nm:.9g}",
        f"{r.xi:.9g}",
        f"{r.xi_lo:.9g}",
        f"{r.xi_hi:.9g}",
        f"{r.mu:.9g}",
        int(r.valid),
        int(r.observable),
        r.surface.name.lower(),
        r.state.name.lower(),
        f"{r.v_sigma_mps:.9g}",
    ]


RESULT_TOPIC = "/playback/estimate"
RESULT_SCHEMA = {
    "type": "object",
    "title": "friction_estimator.PlaybackEstimate",
    "properties": {
        **{
            name: {"type": ["number", "null"]}
            for name in (
                "t_s",
                "v_mps",
                "wr_radps",
                "tb_nm",
                "slip_mps",
                "xi",
                "xi_lo",
                "xi_hi",
                "mu",
            )
        },
        **{name: {"type": "boolean"} for name in ("inputs_valid", "valid", "observable")},
        "surface": {"type": "string"},
        "state": {"type": "string"},
        "corner": {"type": "string"},
        "v_sigma_mps": {"type": ["number", "null"]},
    },
}


def _num(x: float) -> float | None:
    return None if x != x else x


def mcap_body(r: TickRecord, radius_m: float) -> bytes:
    """One record as a ``/playback/estimate`` message (JSON, null for a missing number);
    ``radius_m``: its corner's rolling radius (the slip)."""
    return json.dumps(
        {
            "t_s": r.t_s,
            "v_mps": _num(r.v_mps),
            "wr_radps": _num(r.wr_radps),
            "tb_nm": _num(r.tb_nm),
            "slip_mps": _num(r.v_mps - radius_m * r.wr_radps),
            "xi": _num(r.xi),
            "xi_lo": _num(r.xi_lo),
            "xi_hi": _num(r.xi_hi),
            "mu": _num(r.mu),
            "inputs_valid": r.inputs_valid,
            "valid": r.valid,
            "observable": r.observable,
            "surface": r.surface.name.lower(),
            "state": r.state.name.lower(),
            "corner": r.corner,
            "v_sigma_mps": _num(r.v_sigma_mps),
        }
    ).encode()


class LogHistogram:
    """Counts of positive values in logarithmic bins, for percentiles in fixed memory.

    Bins are `BINS_PER_DECADE` to a decade from `LO` to `HI` (values beyond fall in the end
    bins): a percentile is read as its bin's geometric centre, within 0.06% of the value.
    """

    LO, HI, BINS_PER_DECADE = 1e-4, 1e4, 2000

    def __init__(self) -> None:
        self.counts = np.zeros(int(math.log10(self.HI / self.LO) * self.BINS_PER_DECADE), np.int64)

    def add(self, values: np.ndarray) -> None:
        """Count the finite values (others are ignored)."""
        v = values[np.isfinite(values)]
        k = np.floor(np.log10(np.maximum(v, self.LO) / self.LO) * self.BINS_PER_DECADE)
        np.add.at(self.counts, np.clip(k.astype(np.int64), 0, len(self.counts) - 1), 1)

    def percentile(self, p: float) -> float:
        """The p-th percentile (0 to 100) of what was counted (nan if nothing was)."""
        n = int(self.counts.sum())
        if n == 0:
            return math.nan
        rank = p / 100 * (n - 1)  # as numpy's linear percentile places it
        k = int(np.searchsorted(np.cumsum(self.counts), int(rank) + 1))
        return self.LO * 10 ** ((k + 0.5) / self.BINS_PER_DECADE)


class CornerStats:
    """Validity, validity gaps and xi/mu percentiles per surface class of one corner's records,
    accumulated chunk by chunk."""

    def __init__(self) -> None:
        self.n = 0
        self.valid = 0
        self.observable = 0
        self.gaps = 0
        self.longest_gap = 0
        self._run = 0  # invalid records since the last valid one
        self._seen_valid = False
        self._hists: dict[SurfaceClass, tuple[LogHistogram, LogHistogram]] = {}

    def add(self, rows: list[TickRecord]) -> None:
        """Count a chunk of this corner's records, in order."""
        valid = np.fromiter((r.valid for r in rows), bool, len(rows))
        self.n += len(rows)
        self.valid += int(valid.sum())
        self.observable += sum(r.observable for r in rows)
        idx = np.flatnonzero(valid)
        if idx.size == 0:
            self._run += len(rows)
            return
        gaps = np.diff(idx) - 1
        gaps = gaps[gaps > 0].tolist()
        first = self._run + int(idx[0])
        if self._seen_valid and first:
            gaps.append(first)
        self.gaps += len(gaps)
        self.longest_gap = max([self.longest_gap, *gaps])
        self._run = len(rows) - 1 - int(idx[-1])
        self._seen_valid = True
        by_class: dict[SurfaceClass, list[TickRecord]] = {}
        for i in idx:
            by_class.setdefault(rows[i].surface, []).append(rows[i])
        for cls, sel in by_class.items():
            xi, mu = self._hists.setdefault(cls, (LogHistogram(), LogHistogram()))
            xi.add(np.array([r.xi for r in sel]))
            mu.add(np.array([r.mu for r in sel]))

    def summary(self, period_s: float) -> dict[str, Any]:
        """The summary's per-corner block."""
        per_class = {}
        for cls in SurfaceClass:
            if cls not in self._hists:
                continue
            xi, mu = self._hists[cls]
            per_class[cls.name.lower()] = {
                "periods": int(xi.counts.sum()),
                **{
                    name: {q: h.percentile(p) for q, p in (("p5", 5), ("median", 50), ("p95", 95))}
                    for name, h in (("xi", xi), ("mu", mu))
                },
            }
        return {
            "observable_fraction": self.observable / self.n if self.n else 0.0,
            "valid_fraction": self.valid / self.n if self.n else 0.0,
            "validity_gaps": {"count": self.gaps, "longest_s": self.longest_gap * period_s},
            "per_surface": per_class,
        }


class Thinned:
    """At most about `CAP` records of one corner for the report's plot: every ``stride``-th,
    the stride doubling each time the list fills (so the whole drive stays in view)."""

    CAP = 40_000

    def __init__(self) -> None:
        self.rows: list[TickRecord] = []
        self.stride = 1
        self._seen = 0

    def add(self, rows: list[TickRecord]) -> None:
        """Offer a chunk of this corner's records, in order."""
        for r in rows:
            if self._seen % self.stride == 0:
                self.rows.append(r)
                if len(self.rows) >= self.CAP:
                    self.rows = self.rows[::2]
                    self.stride *= 2
            self._seen += 1


class LogComparison:
    """Records played back from a service MCAP, compared as they come with the estimates it
    logged (0 differing: bit for bit). Where the logged estimates cannot be read on (a
    damaged file), the comparison stops and `finish` says None."""

    def __init__(self, path: Path) -> None:
        self._path = path
        self._f: Any = None
        self._logged: Iterator[dict[str, Any]] = iter(())
        self.differ = 0
        self._extra = 0  # records with no logged estimate to compare with
        self.broken = False
        self._opened = False

    def _open(self) -> None:
        from mcap.reader import make_reader

        self._opened = True
        self._f = self._path.open("rb")
        self._logged = (
            json.loads(m.data)
            for _, _, m in make_reader(self._f).iter_messages(
                topics=["/estimate"], log_time_order=False
            )
        )

    def _next(self) -> dict[str, Any] | None:
        try:
            if not self._opened:
                self._open()
            d = next(self._logged, None)
            if d is not None and not isinstance(d, dict):
                raise TypeError("an /estimate record that is not an object")
            return d
        except Exception:  # a damaged file fails in the readers' own ways
            self.broken = True
            return None

    def add(self, rows: list[TickRecord]) -> None:
        for r in rows:
            d = None if self.broken else self._next()
            if self.broken:
                return
            if d is None:
                self._extra += 1
                continue
            xi = d["xi"] if d["xi"] is not None else math.nan
            same_xi = (xi == r.xi) or (xi != xi and r.xi != r.xi)
            if not (same_xi and d["valid"] == r.valid and d["observable"] == r.observable):
                self.differ += 1

    def finish(self) -> int | None:
        """Records that differ, plus those on one side only; None if the log could not be
        read to its end."""
        left = 0
        while not self.broken and self._next() is not None:
            left += 1
        differ = None if self.broken else self.differ + self._extra + left
        self.close()
        return differ

    def close(self) -> None:
        """Close the log (without comparing the rest)."""
        if self._f is not None:
            self._f.close()
            self._f = None
        self.broken = True  # nothing more is read


class ResultSink:
    """Writes one input's ``estimates.csv`` and ``results.mcap`` as records come, and keeps
    what its summary and report need.

    Parameters
    ----------
    out : Path
        The input's result folder (it exists).
    source : Path
        The input (named in the MCAP's metadata).
    corners : tuple of str
        The configuration's corners, in order.
    keep_all : bool
        Also keep every record in `records` (for scoring against a recorded truth, which only
        a simulated drive of bounded length has).
    compare : Path or None
        A service MCAP whose logged estimates the records are compared with.
    radii : dict of str to float, optional
        Each corner's rolling radius [m], for the slip in ``results.mcap`` (absent: NaN).
    """

    CHUNK = 8192
    """Records gathered before they are written and counted."""

    def __init__(
        self,
        out: Path,
        source: Path,
        corners: tuple[str, ...],
        keep_all: bool = False,
        compare: Path | None = None,
        radii: dict[str, float] | None = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        self.out = out
        self._radii = dict(radii or {})
        self.corners = corners
        self.stats = {c: CornerStats() for c in corners}
        self.thinned = {c: Thinned() for c in corners}
        self.records: list[TickRecord] | None = [] if keep_all else None
        self.times_ns: list[int] | None = [] if keep_all else None
        self.comparison = LogComparison(compare) if compare is not None else None
        self._pending: list[tuple[TickRecord, int]] = []
        self._parts = [part_name(out / "estimates.csv"), part_name(out / "results.mcap")]
        self._csv_file = self._parts[0].open("w", newline="")
        self._csv = csv.writer(self._csv_file)
        self._csv.writerow(CSV_HEADER)
        self._mcap_file = self._parts[1].open("wb")
        self._mcap = Writer(self._mcap_file, compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library="estimator-svc playback")
        sid = self._mcap.register_schema(
            str(RESULT_SCHEMA["title"]), "jsonschema", json.dumps(RESULT_SCHEMA).encode()
        )
        self._channel = self._mcap.register_channel(RESULT_TOPIC, "json", sid)
        self.rows = 0
        self._source = source

    def add(self, rows: list[TickRecord], now_ns: int) -> None:
        """The records of one period, at its recorded time."""
        self._pending += [(r, now_ns) for r in rows]
        if len(self._pending) >= self.CHUNK:
            self._flush()

    def _flush(self) -> None:
        chunk, self._pending = self._pending, []
        if not chunk:
            return
        self.rows += len(chunk)
        self._csv.writerows(csv_row(r) for r, _ in chunk)
        for r, t_ns in chunk:
            self._mcap.add_message(
                self._channel,
                log_time=t_ns,
                data=mcap_body(r, self._radii.get(r.corner, math.nan)),
                publish_time=t_ns,
            )
        records = [r for r, _ in chunk]
        for c in self.corners:
            mine = [r for r in records if r.corner == c]
            self.stats[c].add(mine)
            self.thinned[c].add(mine)
        if self.records is not None and self.times_ns is not None:
            self.records += records
            self.times_ns += [t for _, t in chunk]
        if self.comparison is not None:
            self.comparison.add(records)

    def report_rows(self) -> list[TickRecord]:
        """The records the report draws: every corner's thinned trace."""
        return [r for c in self.corners for r in self.thinned[c].rows]

    def finish(self) -> None:
        """Write what is pending and rename the files into place."""
        self._flush()
        meta = {"source": str(self._source), "periods": str(self.rows)}
        self._mcap.add_metadata("playback", meta)
        self._mcap.finish()
        self._mcap_file.close()
        self._csv_file.close()
        os.replace(self._parts[0], self.out / "estimates.csv")
        os.replace(self._parts[1], self.out / "results.mcap")

    def discard(self) -> None:
        """Close and remove the unfinished files (the input failed)."""
        for f in (self._csv_file, self._mcap_file):
            f.close()
        for p in self._parts:
            p.unlink(missing_ok=True)
        if self.comparison is not None:
            self.comparison.close()
