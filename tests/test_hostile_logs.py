"""Playback of recordings as they come from the field, and as a careless or hostile user hands
them over: every input ends in a result or in one line naming it, the batch goes on past a bad
one, and nothing is written outside ``--out``."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import can

from sim_ecu.ecu import EcuConfig, SimulatedEcu
from sim_ecu.scenarios import default_sensors, get_scenario

from .conftest import truth_of
from .test_playback import _stamped, _write

GOOD = ("drive.candump", "drive.txt", "DRIVE.LOG", "garbage.log")
"""Inputs with frames the configuration maps: each must play."""
BAD = (
    "junk.log",
    "junk.asc",
    "junk.trc",
    "junk.blf",
    "empty.log",
    "empty.mcap",
    "junk.mcap",
    "truncated.mcap",
    "foreign.mcap",
    "unmapped.log",
    "notes.csv",
)
"""Inputs that cannot be played: each must be named on one line of stderr."""


def _corpus(tmp_path: Path) -> Path:
    src = tmp_path / "in"
    src.mkdir()
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(), duration_s=0.5), truth_of("paper", 1e3))
    frames = _stamped(ecu, [0.0])
    for name in ("drive.candump", "drive.txt", "DRIVE.LOG"):
        _write(src / name, frames)
    good = (src / "drive.txt").read_text().splitlines(keepends=True)
    junk = ["hello world\n", "(abc) can0 123#00\n", "(nan) can0 123#00\n", "(inf) can0 1#00\n"]
    junk += ["(1700000000.1) can0 123#ZZ\n", "(1700000000.1) can0 123#0\n", "\x00\x01\n"]
    (src / "garbage.log").write_text("".join(good[:100] + junk + good[100:]))
    rng = random.Random(7)
    for name in ("junk.log", "junk.asc", "junk.trc", "junk.blf", "junk.mcap"):
        (src / name).write_bytes(bytes(rng.randrange(256) for _ in range(4000)))
    (src / "empty.log").write_bytes(b"")
    (src / "empty.mcap").write_bytes(b"")
    # An MCAP of someone else's (playback's own results file), and one cut short.
    foreign = _played_results(tmp_path, src / "drive.txt")
    (src / "foreign.mcap").write_bytes(foreign)
    (src / "truncated.mcap").write_bytes(foreign[: len(foreign) // 3])
    # Frames on IDs the configuration does not map.
    for m in frames:
        m.arbitration_id = 0x7F0
    _write(src / "unmapped.log", frames)
    (src / "notes.csv").write_text("a,b\n1,2\n")
    return src


def _played_results(tmp_path: Path, log: Path) -> bytes:
    out = tmp_path / "first"
    res = _playback([log], tmp_path, out)
    assert res.returncode == 0, res.stderr
    return next(out.glob("*/results.mcap")).read_bytes()


RSS_PROBE = (
    "import resource, subprocess, sys; r = subprocess.run(sys.argv[2:]); "
    "open(sys.argv[1], 'w').write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)); "
    "sys.exit(r.returncode)"
)
"""Runs a command and writes the peak RSS [kB] of its process tree (the largest one) to a file."""


def _playback(
    inputs: list[Path], tmp_path: Path, out: Path, *extra: str, rss: Path | None = None
) -> subprocess.CompletedProcess[str]:
    cfg = tmp_path / "svc.toml"
    if not cfg.exists():
        cfg.write_text('[bus]\ninterface = "virtual"\n')
    probe = [sys.executable, "-c", RSS_PROBE, str(rss)] if rss is not None else []
    return subprocess.run(
        probe
        + [sys.executable, "-m", "estimator_svc", "playback", *map(str, inputs)]
        + ["--config", str(cfg), "--out", str(out), *extra],
        capture_output=True,
        text=True,
        timeout=300,
    )


def _no_traceback(res: subprocess.CompletedProcess[str]) -> None:
    """No traceback in a run's output; if there is one, its last lines are the message (pytest
    cuts long messages short, and the exception is at the end)."""
    for text in (res.stderr, res.stdout):
        if "Traceback" in text:
            lines = text[text.index("Traceback") :].splitlines()
            end = next(
                (k for k in range(1, len(lines)) if not lines[k].startswith(" ")), len(lines) - 1
            )
            raise AssertionError(" | ".join(lines[max(1, end - 2) : end + 1]))


def test_every_hostile_input_ends_in_a_result_or_one_line(tmp_path: Path) -> None:
    src = _corpus(tmp_path)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    out = tmp_path / "out"
    rss = tmp_path / "rss.txt"
    res = _playback([src / n for n in GOOD + BAD], tmp_path, out, rss=rss)
    _no_traceback(res)
    assert res.returncode == 1, res.stderr  # some inputs failed
    merged = json.loads((out / "summary.json").read_text())
    played = {Path(r["input"]).name for r in merged["per_input"]}
    failed = {Path(r["input"]).name: r["error"] for r in merged["failed"]}
    assert played == set(GOOD)
    assert set(failed) == set(BAD)
    errors = [line for line in res.stderr.splitlines() if line.startswith("estimator-svc: ")]
    for name in BAD:
        # One line each, naming the input.
        assert sum(1 for line in errors if f" {name}: " in line) == 1, (name, res.stderr)
    assert "no frame" in failed["empty.log"] or "empty file" in failed["empty.log"]
    assert "maps" in failed["unmapped.log"]
    assert "mcap-recover" in failed["truncated.mcap"]
    # The garbage lines were skipped and counted, not played.
    garbage = json.loads((out / "garbage" / "summary.json").read_text())
    assert garbage["timeline"]["skipped"]["lines"] == 7
    assert garbage["timeline"]["skipped"]["first_line"] == 101
    # Memory stays bounded: the batch's largest process under 600 MB (a playback process
    # takes about 100 MB). A log that stepped every silent period, or a reader that took
    # random bytes for one huge record, ran to 1-2 GB.
    peak_mb = int(rss.read_text()) / 1024.0
    assert peak_mb < 600.0, peak_mb
    # Nothing outside --out was written or touched.
    after = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    outside = {p: t for p, t in after.items() if out not in p.parents and p != rss}
    assert outside == before  # (rss.txt is the probe's, not playback's)


def test_fail_fast_starts_no_input_after_the_first_bad_one(tmp_path: Path) -> None:
    src = tmp_path / "in"
    src.mkdir()
    (src / "junk.blf").write_bytes(b"\x00" * 100)
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(), duration_s=0.3), truth_of("paper", 1e3))
    _write(src / "drive.log", _stamped(ecu, [0.0]))
    out = tmp_path / "out"
    # One process, so that the second input is not already running when the first fails.
    res = _playback(
        [src / "junk.blf", src / "drive.log"], tmp_path, out, "--fail-fast", "--jobs", "1"
    )
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    failed = {
        Path(r["input"]).name: r["error"]
        for r in json.loads((out / "summary.json").read_text())["failed"]
    }
    assert set(failed) == {"junk.blf", "drive.log"}
    assert "not played (--fail-fast)" in failed["drive.log"]
    assert not (out / "drive").exists()
    # The default goes on past it.
    res = _playback([src / "junk.blf", src / "drive.log"], tmp_path, tmp_path / "out2")
    assert res.returncode == 1
    assert (tmp_path / "out2" / "drive" / "summary.json").exists()


WRITERS = {
    ".asc": can.ASCWriter,
    ".blf": can.BLFWriter,
    ".csv": can.CSVWriter,
    ".log": can.CanutilsLogWriter,
    ".trc": can.TRCWriter,
    ".db": can.SqliteWriter,
}
"""Every format python-can both writes and reads (``.mf4`` needs asammdf, not installed: it is
tried as random bytes only)."""


def _damaged(data: bytes, how: str, rng: random.Random) -> bytes:
    if how == "empty":
        return b""
    if how == "truncated":
        return data[: len(data) // 3]
    if how == "bitflips":  # 16 bits flipped in the middle half
        out = bytearray(data)
        for _ in range(16):
            k = rng.randrange(len(out) // 4, 3 * len(out) // 4)
            out[k] ^= 1 << rng.randrange(8)
        return bytes(out)
    return bytes(rng.randrange(256) for _ in range(len(data) // 4 or 100))  # random bytes


def _service_mcap(tmp_path: Path) -> bytes:
    """An MCAP the service wrote, of a 0.5 s run on the simulated ECU's frames."""
    from estimator_svc.runtime import config as cfg_mod
    from estimator_svc.runtime.service import Service
    from sim_ecu.scheduled_bus import ScheduledBus, frame_table

    cfg = cfg_mod.load(overrides={"log": {"enabled": True, "directory": str(tmp_path / "svc")}})
    svc = Service(cfg)
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors()), truth_of("paper", 1e3))
    svc.bus = ScheduledBus(frame_table(ecu, svc.mapping.can_filters()))
    svc.run(0.5)
    assert svc.mcap is not None
    (path,) = svc.mcap.files
    return path.read_bytes()


def _good_logs(tmp_path: Path) -> tuple[Path, list[can.Message]]:
    """A folder with the same 0.5 s drive in every format python-can writes, and a service
    MCAP; and the drive's frames."""
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(), duration_s=0.5), truth_of("paper", 1e3))
    frames = _stamped(ecu, [0.0])
    good = tmp_path / "good"
    good.mkdir()
    for suffix, writer_type in WRITERS.items():
        writer = writer_type(str(good / f"drive{suffix}"))
        for m in frames:
            writer.on_message_received(m)
        writer.stop()
    (good / "drive.mcap").write_bytes(_service_mcap(tmp_path))
    return good, frames


def test_every_format_damaged_every_way_ends_in_a_result_or_one_line(tmp_path: Path) -> None:
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(), duration_s=0.5), truth_of("paper", 1e3))
    good, frames = _good_logs(tmp_path)
    src = tmp_path / "in"
    src.mkdir()
    rng = random.Random(11)
    inputs = []
    for g in sorted(good.iterdir()):
        data = g.read_bytes()
        for how in ("good", "empty", "truncated", "bitflips", "random"):
            p = src / f"{how}-{g.name}"
            p.write_bytes(data if how == "good" else _damaged(data, how, rng))
            inputs.append(p)
    (src / "random.mf4").write_bytes(_damaged(b"\x00" * 4000, "random", rng))
    inputs.append(src / "random.mf4")
    # Text formats with lines that are not frames mixed in, and a candump log whose stamps
    # have a gap, a jump back and blocks out of order.
    for g in sorted(good.glob("drive.*")):
        if g.suffix in (".asc", ".csv", ".log", ".trc"):
            lines = g.read_text().splitlines(keepends=True)
            mixed = lines[:40] + ["hello world\n", "\x00\x01 ;;;\n", "1e999 x y\n"] + lines[40:]
            (src / f"garbage-{g.name}").write_text("".join(mixed))
            inputs.append(src / f"garbage-{g.name}")
    later = _stamped(ecu, [3600.0])
    earlier = _stamped(ecu, [-7200.0])
    swapped = []
    for k in range(0, len(frames) - 40, 40):  # blocks of 20 frames swapped pairwise
        swapped += frames[k + 20 : k + 40] + frames[k : k + 20]
    _write(src / "timeline.log", swapped + later + earlier)
    inputs.append(src / "timeline.log")
    (tmp_path / "svc.toml").write_text('[bus]\ninterface = "virtual"\n')
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    out = tmp_path / "out"
    rss = tmp_path / "rss.txt"
    res = _playback(inputs, tmp_path, out, rss=rss)
    _no_traceback(res)
    assert "internal error" not in res.stderr  # a damaged file is the file's error, not ours
    assert res.returncode in (0, 1), res.stderr
    merged = json.loads((out / "summary.json").read_text())
    played = {Path(r["input"]).name for r in merged["per_input"]}
    failed = {Path(r["input"]).name for r in merged["failed"]}
    # Every input either played or failed, never both, none lost.
    assert played | failed == {p.name for p in inputs} and not played & failed
    # Every good file of every format plays, and so do the garbage-mixed and timeline ones.
    must_play = {p.name for p in inputs if p.name.startswith(("good-", "garbage-", "timeline"))}
    assert must_play <= played, must_play - played
    assert {p.name for p in inputs if p.name.startswith("empty-")} <= failed
    for name in failed:  # one line each in all of stderr, naming the input
        lines = [line for line in res.stderr.splitlines() if f"{name}: " in line]
        assert len(lines) == 1 and lines[0].startswith("estimator-svc: "), (name, lines)
    timeline = json.loads((out / "timeline" / "summary.json").read_text())["timeline"]
    assert timeline["outages"] >= 1 and timeline["backward_jumps"] >= 1
    assert timeline["reordered_frames"] > 0
    peak_mb = int(rss.read_text()) / 1024.0
    assert peak_mb < 600.0, peak_mb  # as in the corpus test above
    after = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    outside = {p: t for p, t in after.items() if out not in p.parents and p != rss}
    assert outside == before


def test_damaged_logs_of_every_format_end_in_a_result_or_a_log_error(tmp_path: Path) -> None:
    from estimator_svc.apps.can_logs import LogError
    from estimator_svc.apps.playback import play_one
    from estimator_svc.runtime import config as cfg_mod

    good, _ = _good_logs(tmp_path)
    cfg = cfg_mod.load()
    rng = random.Random(5)
    refused = dict.fromkeys((g.suffix for g in good.iterdir()), 0)
    # A flip may land in compressed data (zstd in an MCAP, zlib in a BLF), a length, an
    # opcode, a JSON record, a text line or a sqlite page: the readers fail in their own
    # ways, every one of which must come out as a LogError naming the file (not as one of
    # ours: the batch would call it an internal error).
    # A cut anywhere likewise (a cut sqlite log holds rows with NULL in them).
    for g in sorted(good.iterdir()):
        data = g.read_bytes()
        for k in range(20):
            damaged = bytearray(data)
            if k < 12:
                for _ in range(rng.choice([1, 4, 16, 64])):
                    i = rng.randrange(len(damaged))
                    damaged[i] ^= 1 << rng.randrange(8)
            else:
                damaged = damaged[: rng.randrange(1, len(damaged))]
            path = tmp_path / f"damaged{k}{g.suffix}"
            path.write_bytes(bytes(damaged))
            try:
                play_one(path, cfg, tmp_path / "out" / f"{g.suffix[1:]}{k}")
            except LogError as exc:
                # One printable line (no bytes of the file quoted back raw).
                assert str(exc).startswith(path.name) and str(exc).isprintable(), str(exc)
                refused[g.suffix] += 1
    # (the flips do damage: the binary formats refuse some)
    assert refused[".mcap"] > 0 and refused[".blf"] > 0, refused


def test_an_input_gone_before_its_turn_is_its_own_one_line_error(tmp_path: Path) -> None:
    from estimator_svc.apps.playback import _play_in_worker

    gone = tmp_path / "drive.log"  # listed in the batch, deleted before a worker reached it
    r = _play_in_worker((gone, None, {}, tmp_path / "out" / "drive", None))
    assert r["error"] == "drive.log: No such file or directory", r
