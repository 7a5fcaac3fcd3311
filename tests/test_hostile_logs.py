"""Playback of recordings as they come from the field, and as a careless or hostile user hands
them over: every input ends in a result or in one line naming it, the batch goes on past a bad
one, and nothing is written outside ``--out``."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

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


def test_every_hostile_input_ends_in_a_result_or_one_line(tmp_path: Path) -> None:
    src = _corpus(tmp_path)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    out = tmp_path / "out"
    rss = tmp_path / "rss.txt"
    res = _playback([src / n for n in GOOD + BAD], tmp_path, out, rss=rss)
    assert "Traceback" not in res.stderr + res.stdout, res.stderr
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
