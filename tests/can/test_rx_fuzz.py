"""The whole receive path under a million random and mutated frames.

Frames go through `InputParser.feed` and `update` the way the service's period does (drain a
few frames at one time stamp, then update and read the inputs): the simulated ECU's frames of a
hard-braking run (realistic noise) every 1 ms, each kept with probability 0.9, and a Poisson
number (mean 4) of hostile frames per period between them:

* random identifiers (standard and extended), lengths 0-8 and CAN FD lengths up to 64, payloads;
* the mapped identifiers with random lengths, or with random payloads and a correct checksum;
* the ECU's frame with 1-3 bit flips, with and without the checksum repaired; the previous frame
  again (a replayed counter); the counter skipped ahead; the mapped signal at 0, at its DBC
  maximum, one step beyond, at the DBC's invalid value, at 0xFFFE or random;
* error frames (some with the bus-off bit), remote frames, the mapped IDs as extended IDs;
* now and then 15 ms of silence (the inputs time out).

After every period: no exception has escaped, and every input the parser calls valid is finite
and within its DBC range (in the observer's unit, with the half-step tolerance of the range
check), and a valid wheel speed respects the wheel-vs-vehicle margin. The counters add up to the
frames fed and every rejection path has been taken. Resident memory may grow by less than 5 MB
after a warm-up batch. A second, smaller run does the same on a foreign DBC (Motorola signals,
XOR checksum, an unprotected brake message).
"""

from __future__ import annotations

import gc
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import can
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator_svc.adapters.can import e2e
from estimator_svc.adapters.can.mapping import Mapping, resolve, tx_message
from estimator_svc.adapters.can.rx import CAN_ERR_BUSOFF, InputParser
from estimator_svc.adapters.can.tx import FrameEncoder
from estimator_svc.runtime import config as cfg_mod
from sim_ecu.ecu import EcuConfig, SimulatedEcu
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario

from ..conftest import truth_of
from .test_config_mapping import OTHER_CONFIG, OTHER_DBC

MS = 1_000_000
NAMES = ("vehicle_speed", "wheel_speed", "brake")
FD_LENGTHS = np.array([12, 16, 20, 24, 32, 48, 64])
WIDTH = 64
"""Bytes per generated payload (the longest CAN FD frame)."""
RSS_LIMIT_BYTES = 5 * 1024 * 1024
SEED = 20240605


class Kind(IntEnum):
    LIVE = 0
    RANDOM_ANY = 1
    RANDOM_LENGTH = 2
    RANDOM_CHECKED = 3
    FLIP = 4
    FLIP_CHECKED = 5
    REPLAY = 6
    SKIP = 7
    EDGE = 8
    ERROR = 9
    REMOTE = 10
    EXTENDED = 11


HOSTILE = {
    Kind.RANDOM_ANY: 0.10,
    Kind.RANDOM_LENGTH: 0.10,
    Kind.RANDOM_CHECKED: 0.15,
    Kind.FLIP: 0.10,
    Kind.FLIP_CHECKED: 0.14,
    Kind.REPLAY: 0.08,
    Kind.SKIP: 0.08,
    Kind.EDGE: 0.12,
    Kind.ERROR: 0.05,
    Kind.REMOTE: 0.03,
    Kind.EXTENDED: 0.05,
}
"""Share of each kind among the hostile frames."""
LIVE_KEEP = 0.9
HOSTILE_PER_PERIOD = 4.0
SILENCE_PROBABILITY = 0.002
SILENCE_MS = 15
WARM_UP_BATCHES = 10


# -- checksums, independently of estimator_svc.adapters.can.e2e ---------------------------------


def _crc8_table(poly: int) -> np.ndarray:
    table = np.zeros(256, dtype=np.uint8)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table[byte] = crc
    return table


J1850 = _crc8_table(0x1D)


def crc8_j1850_id(data: np.ndarray, ids: np.ndarray, skip: int) -> np.ndarray:
    """CRC-8 SAE J1850 (init and final XOR 0xFF) of each row's bytes 0-7 but ``skip``, then
    the ID's low byte."""
    crc = np.full(data.shape[0], 0xFF, dtype=np.uint8)
    for j in range(8):
        if j != skip:
            crc = J1850[crc ^ data[:, j]]
    crc = J1850[crc ^ (ids & 0xFF).astype(np.uint8)]
    return crc ^ np.uint8(0xFF)


def xor8(data: np.ndarray, ids: np.ndarray, skip: int) -> np.ndarray:
    cols = [j for j in range(8) if j != skip]
    return np.bitwise_xor.reduce(data[:, cols], axis=1)


CHECKSUMS: dict[str, Callable[[np.ndarray, np.ndarray, int], np.ndarray]] = {
    "crc8-j1850-id": crc8_j1850_id,
    "xor8": xor8,
}


def test_the_vectorised_checksums_agree_with_the_service(mapping: Mapping) -> None:
    rng = np.random.default_rng(SEED)
    data = rng.integers(0, 256, (200, 8), dtype=np.uint8)
    ids = rng.integers(0, 0x800, 200)
    # The standard check value: CRC-8 SAE J1850 of "123456789" is 0x4B (no byte skipped, the
    # ninth character in the place of the ID byte).
    row = np.frombuffer(b"12345678", np.uint8)[None, :]
    assert crc8_j1850_id(row, np.array([ord("9")]), skip=8)[0] == 0x4B
    for fn_name, ours in CHECKSUMS.items():
        theirs = e2e.CHECKSUMS[fn_name]
        assert theirs is not None
        got = ours(data, ids, 7)
        assert all(int(got[i]) == theirs(bytes(data[i]), int(ids[i]), 7) for i in range(200))


# -- the frame generator -----------------------------------------------------------------------


@dataclass
class Batch:
    """Frames of ``periods`` consecutive periods, in the order they are fed."""

    starts: np.ndarray
    """Index of each period's first frame (one more entry at the end)."""
    silence: np.ndarray
    ids: list[int]
    extended: list[bool]
    error: list[bool]
    remote: list[bool]
    fd: list[bool]
    dlc: list[int]
    payload: list[bytes]
    kinds: np.ndarray


@dataclass
class Fuzzer:
    """Makes batches of live and hostile frames for one mapping."""

    mapping: Mapping
    live: np.ndarray
    """(messages, samples, 8) payloads of the live stream, counters and checksums in order."""
    rng: np.random.Generator
    edits: bool = True
    """Whether the signal and counter layout of the project's DBC may be edited (EDGE, SKIP)."""
    ids: np.ndarray = field(init=False)
    checksum: list[tuple[int, Callable[[np.ndarray, np.ndarray, int], np.ndarray]] | None] = field(
        init=False
    )

    def __post_init__(self) -> None:
        specs = [self.mapping.input_message[n] for n in self._messages()]
        self.ids = np.array([s.frame_id for s in specs])
        self.checksum = []
        for s in specs:
            prot = s.protection
            fn = CHECKSUMS.get(prot.algorithm) if prot.checksum is not None else None
            self.checksum.append(None if fn is None else (prot.checksum_byte, fn))
        self.edge_raw = []
        for name in self._messages():
            check = self.mapping.inputs[name].signal
            top = int(round((check.maximum or 0.0) / check.scale))
            self.edge_raw.append(
                np.array([0, top, top + 1, check.invalid_raw or 0xFFFF, 0xFFFE], dtype=np.int64)
            )

    def _messages(self) -> list[str]:
        """One input per distinct message, in the order of ``live``."""
        seen: dict[str, str] = {}
        for name in NAMES:
            seen.setdefault(self.mapping.input_message[name].db.name, name)
        return list(seen.values())

    def _fix_checksums(self, data: np.ndarray, msg: np.ndarray, rows: np.ndarray) -> None:
        for m, cs in enumerate(self.checksum):
            sel = rows[msg[rows] == m]
            if cs is not None and sel.size:
                byte, fn = cs
                data[sel, byte] = fn(data[sel, :8], self.ids[msg[sel]], byte)

    def batch(self, periods: int, first_period: int) -> Batch:
        rng = self.rng
        n_msg, n_samples = self.live.shape[:2]
        keep = rng.random((periods, n_msg)) < LIVE_KEEP
        n_hostile = rng.poisson(HOSTILE_PER_PERIOD, periods)
        kinds_p = np.array(list(HOSTILE.values()))
        hostile_kinds = np.array(list(HOSTILE))
        if not self.edits:
            drop = np.isin(hostile_kinds, [Kind.EDGE, Kind.SKIP])
            kinds_p[drop] = 0.0
        kinds_p = kinds_p / kinds_p.sum()
        h = int(n_hostile.sum())
        each = np.arange(periods)
        period = np.concatenate([np.repeat(each, n_msg)[keep.ravel()], np.repeat(each, n_hostile)])
        kind = np.concatenate(
            [np.zeros(int(keep.sum()), dtype=np.int64), rng.choice(hostile_kinds, h, p=kinds_p)]
        )
        msg = np.concatenate(
            [np.tile(np.arange(n_msg), periods)[keep.ravel()], rng.integers(0, n_msg, h)]
        )
        order = np.lexsort((rng.random(period.size), period))
        period, kind, msg = period[order], kind[order], msg[order]
        n = period.size
        sample = (first_period + period) % n_samples
        data = np.zeros((n, WIDTH), dtype=np.uint8)
        data[:, :8] = self.live[msg, sample]
        ids = self.ids[msg].copy()
        extended = np.zeros(n, dtype=bool)
        error = np.zeros(n, dtype=bool)
        remote = np.zeros(n, dtype=bool)
        fd = np.zeros(n, dtype=bool)
        dlc = np.full(n, 8)

        def rows(k: Kind) -> np.ndarray:
            return np.flatnonzero(kind == k)

        r = rows(Kind.RANDOM_ANY)
        extended[r] = rng.random(r.size) < 0.3
        ids[r] = rng.integers(0, np.where(extended[r], 2**29, 2**11))
        dlc[r] = rng.integers(0, 9, r.size)
        data[r] = rng.integers(0, 256, (r.size, WIDTH), dtype=np.uint8)
        r = rows(Kind.RANDOM_LENGTH)
        fd[r] = rng.random(r.size) < 0.3
        dlc[r] = np.where(fd[r], rng.choice(FD_LENGTHS, r.size), rng.integers(0, 9, r.size))
        data[r] = rng.integers(0, 256, (r.size, WIDTH), dtype=np.uint8)
        r = rows(Kind.RANDOM_CHECKED)
        data[r, :8] = rng.integers(0, 256, (r.size, 8), dtype=np.uint8)
        self._fix_checksums(data, msg, r)
        for k, repair in ((Kind.FLIP, False), (Kind.FLIP_CHECKED, True)):
            r = rows(k)
            for _ in range(3):
                flip = r[rng.random(r.size) < 0.7]
                # Bytes 0-6 when the checksum is repaired (byte 7 is recomputed anyway).
                byte = rng.integers(0, 7 if repair else 8, flip.size)
                data[flip, byte] ^= (1 << rng.integers(0, 8, flip.size)).astype(np.uint8)
            if repair:
                self._fix_checksums(data, msg, r)
        r = rows(Kind.REPLAY)
        data[r, :8] = self.live[msg[r], (sample[r] - 1) % n_samples]
        if self.edits:
            r = rows(Kind.SKIP)
            nibble = (data[r, 6] & 0x0F) + rng.integers(1, 16, r.size)
            data[r, 6] = (data[r, 6] & 0xF0) | (nibble & 0x0F).astype(np.uint8)
            self._fix_checksums(data, msg, r)
            r = rows(Kind.EDGE)
            raw = np.array([self.edge_raw[m][rng.integers(0, 5)] for m in msg[r]], dtype=np.int64)
            raw = np.where(rng.random(r.size) < 0.2, rng.integers(0, 2**16, r.size), raw)
            data[r, 0] = (raw & 0xFF).astype(np.uint8)
            data[r, 1] = ((raw >> 8) & 0xFF).astype(np.uint8)
            self._fix_checksums(data, msg, r)
        r = rows(Kind.ERROR)
        error[r] = True
        busoff = np.where(rng.random(r.size) < 0.5, CAN_ERR_BUSOFF, 0)
        ids[r] = rng.integers(0, 2**29, r.size) | busoff
        r = rows(Kind.REMOTE)
        remote[r] = True
        r = rows(Kind.EXTENDED)
        extended[r] = True
        flat = data.tobytes()
        lengths = np.where(remote, 0, dlc).tolist()
        payload = [flat[i * WIDTH : i * WIDTH + L] for i, L in enumerate(lengths)]
        return Batch(
            starts=np.searchsorted(period, np.arange(periods + 1)),
            silence=rng.random(periods) < SILENCE_PROBABILITY,
            ids=ids.tolist(),
            extended=extended.tolist(),
            error=error.tolist(),
            remote=remote.tolist(),
            fd=fd.tolist(),
            dlc=dlc.tolist(),
            payload=payload,
            kinds=kind,
        )


# -- the run -----------------------------------------------------------------------------------


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@dataclass
class Result:
    frames: int = 0
    periods: int = 0
    all_valid_periods: int = 0
    violations: list[str] = field(default_factory=list)
    rss_growth_bytes: int = 0
    seconds: float = 0.0
    kinds: np.ndarray = field(default_factory=lambda: np.zeros(len(Kind), dtype=np.int64))


def run(parser: InputParser, fuzzer: Fuzzer, n_frames: int, periods: int = 512) -> Result:
    """Feed batches until ``n_frames`` have gone in; check the inputs after every period."""
    mapping = parser.mapping
    limits = []
    for name in NAMES:
        binding = mapping.inputs[name]
        c = binding.signal
        tol = 0.5 * abs(c.scale)
        lo = -math.inf if c.minimum is None else (c.minimum - tol) * binding.factor
        hi = math.inf if c.maximum is None else (c.maximum + tol) * binding.factor
        limits.append((name, min(lo, hi), max(lo, hi)))
    lim = mapping.plausibility
    res = Result()
    msg = can.Message()  # one object, its fields rewritten frame by frame
    feed, update, valid, value = parser.feed, parser.update, parser.valid, parser.value
    now = 0
    rss0 = _rss_bytes()
    t0 = time.perf_counter()
    first = 0
    while res.frames < n_frames:
        b = fuzzer.batch(periods, first)
        first += periods
        res.kinds = res.kinds + np.bincount(b.kinds, minlength=len(Kind))
        starts = b.starts.tolist()
        silence = b.silence.tolist()
        for p in range(periods):
            now += MS + (SILENCE_MS * MS if silence[p] else 0)
            for i in range(starts[p], starts[p + 1]):
                msg.arbitration_id = b.ids[i]
                msg.is_extended_id = b.extended[i]
                msg.is_error_frame = b.error[i]
                msg.is_remote_frame = b.remote[i]
                msg.is_fd = b.fd[i]
                msg.dlc = b.dlc[i]
                msg.data = b.payload[i]  # type: ignore[assignment]
                msg.timestamp = now * 1e-9
                feed(msg, now)
            update(now)
            ok = 0
            for name, lo, hi in limits:
                if valid(name):
                    ok += 1
                    x = value(name)
                    if not lo <= x <= hi:  # NaN fails this too
                        res.violations.append(f"{name} valid at {x!r}")
            if valid("wheel_speed") and parser.seq("vehicle_speed"):
                v = abs(value("vehicle_speed"))
                surface = abs(value("wheel_speed")) * mapping.inputs["wheel_speed"].radius_m
                if surface > v + max(lim.speed_margin_mps, lim.speed_margin_fraction * v):
                    res.violations.append(f"wheel {surface} m/s valid against {v} m/s")
            res.all_valid_periods += ok == len(limits)
        res.frames += starts[-1]
        res.periods += periods
        del b  # measure the parser, not the generator's batch
        if first == WARM_UP_BATCHES * periods:
            # By now the allocator has held a batch beside the next one in the making.
            gc.collect()
            rss0 = _rss_bytes()
    gc.collect()
    res.rss_growth_bytes = _rss_bytes() - rss0
    res.seconds = time.perf_counter() - t0
    return res


def _live_from_ecu(mapping: Mapping) -> np.ndarray:
    name = "hard-braking"
    ecu = SimulatedEcu(
        EcuConfig(get_scenario(name), default_sensors(NoiseModel.REALISTIC, seed=5)),
        truth_of(name, 1000.0),
    )
    messages = ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront")
    n = int(round(ecu.duration_s * 1000))
    return np.array(
        [[np.frombuffer(ecu.frame(m, k * 1e-3).data, np.uint8) for k in range(n)] for m in messages]
    )


def _assert_sound(parser: InputParser, res: Result, n_frames: int) -> None:
    s = parser.stats
    assert res.violations == [], res.violations[:10]
    assert s.frames == res.frames >= n_frames
    # Every frame ends in exactly one of these.
    ends = (
        s.accepted + s.bad_length + s.bad_checksum + s.repeated_counter + s.stale_counter
        + s.decode_errors + s.remote_frames + s.unknown_ids + s.error_frames
    )  # fmt: skip
    assert ends == s.frames
    assert res.rss_growth_bytes < RSS_LIMIT_BYTES, res.rss_growth_bytes


def test_a_million_hostile_frames(mapping: Mapping) -> None:
    fuzzer = Fuzzer(mapping, _live_from_ecu(mapping), np.random.default_rng(SEED))
    parser = InputParser(mapping)
    res = run(parser, fuzzer, 1_000_000)
    _assert_sound(parser, res, 1_000_000)
    s = parser.stats
    taken = {
        k: v for k, v in s.as_dict().items()
        if k not in ("decode_errors", "non_finite", "stuck")  # unreachable with this DBC / data
    }  # fmt: skip
    assert all(v > 0 for v in taken.values()), taken
    assert all(res.kinds > 0), res.kinds
    # The checks above were not vacuous: every input was valid in a good share of the periods.
    assert res.all_valid_periods > 0.2 * res.periods, (res.all_valid_periods, res.periods)


def test_hostile_frames_on_a_foreign_dbc(tmp_path: Path) -> None:
    (tmp_path / "other.dbc").write_text(OTHER_DBC)
    (tmp_path / "svc.toml").write_text(OTHER_CONFIG)
    cfg = cfg_mod.load(tmp_path / "svc.toml")
    m = resolve(cfg.can_spec())
    # A live stream from the project's own encoder: 25 -> 15 m/s, the wheel rolling, 1500 kPa.
    enc = {n: FrameEncoder(tx_message(m.db, n, cfg.e2e)) for n in ("ESP_Speeds", "ESP_Brake")}
    t = np.arange(2000) * 1e-3
    v = 25.0 - 5.0 * t
    rpm = v / 0.3 * 60.0 / (2.0 * math.pi)

    def payload(name: str, values: dict[str, float]) -> np.ndarray:
        return np.frombuffer(enc[name].encode(values), np.uint8)

    live = np.array(
        [
            [
                payload("ESP_Speeds", {"VehSpd": x, "WhlSpd_FL": w})
                for x, w in zip(v, rpm, strict=True)
            ],
            [payload("ESP_Brake", {"BrkPrs_FL": 1500.0}) for _ in v],
        ]
    )
    parser = InputParser(m)
    fuzzer = Fuzzer(m, live, np.random.default_rng(SEED + 1), edits=False)
    res = run(parser, fuzzer, 200_000)
    _assert_sound(parser, res, 200_000)
    assert res.all_valid_periods > 0.2 * res.periods


# -- properties of the gradient check (hypothesis) ---------------------------------------------


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 2**16 - 1), st.integers(0, 30), st.booleans()),
        min_size=2,
        max_size=60,
    )
)
def test_consecutive_wheel_samples_never_exceed_the_bound(
    mapping: Mapping, steps: list[tuple[int, int, bool]]
) -> None:
    # Each step: a raw wheel speed, the milliseconds before its period (0: drained with the
    # previous one), and whether one frame is lost before it. Whatever the values, two samples
    # taken one after the other within the timeout differ by at most the bound over the longer
    # of the arrival gap and the frames sent meanwhile, and a valid value is in range.
    spec = mapping.input_message["wheel_speed"]
    enc = FrameEncoder(tx_message(mapping.db, spec.db.name, cfg_mod.load().e2e))
    lim = mapping.plausibility
    parser = InputParser(mapping)
    now, prev_seq, prev = 0, 0, (0.0, 0, 0)  # value, arrival, frames sent
    sent = 0
    for raw, dt_ms, lost in steps:
        now += dt_ms * MS
        if lost:
            enc.counter = (enc.counter + 1) % 16
            sent += 1
        data = enc.encode({"WheelSpeed_FL": raw * 0.005})
        sent += 1
        parser.feed(can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=data), now)
        parser.update(now)
        seq = parser.seq("wheel_speed")
        x = parser.value("wheel_speed")
        if parser.valid("wheel_speed"):
            assert 0.0 <= x <= 300.0 + 0.0025
        if seq != prev_seq:
            px, pnow, psent = prev
            elapsed = max((now - pnow) * 1e-9, (sent - psent) * spec.cycle_s)
            if prev_seq and elapsed <= spec.timeout_s:
                tolerance = mapping.inputs["wheel_speed"].step_tolerance
                bound = lim.max_wheel_accel_radps2 * elapsed + tolerance
                assert abs(x - px) <= bound + 1e-9
            prev_seq, prev = seq, (x, now, sent)
