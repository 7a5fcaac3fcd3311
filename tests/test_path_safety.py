"""No tool overwrites or deletes a file it did not create.

mcap-recover refuses to write over its input (by any spelling) and says when there is nothing
to recover; the log's free-space floor deletes only the service's own logs, and refuses a
floor it cannot meet; playback keeps same-named inputs apart and never writes over an input.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import pytest
from mcap.writer import Writer

from estimator_svc.adapters import mcap_log as mlog
from estimator_svc.runtime import config as cfg_mod

from .test_cli import run_cli as _cli

MIB = 2**20


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _mcap(path: Path, library: str, messages: int = 10, pad: int = 0) -> Path:
    """A small MCAP written by ``library``, padded with junk after its end to ``pad`` bytes."""
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="", library=library)
        sid = w.register_schema("s", "jsonschema", b"{}")
        cid = w.register_channel("/t", "json", sid)
        for k in range(messages):
            w.add_message(cid, log_time=k, data=b"{}", publish_time=k)
        w.finish()
        size = f.tell()
        if pad > size:
            f.write(b"x" * (pad - size))
    return path


@pytest.mark.parametrize("spelling", ["same", "relative", "symlink"])
def test_mcap_recover_refuses_to_write_over_its_input(tmp_path: Path, spelling: str) -> None:
    src = _mcap(tmp_path / "rec.mcap", mlog.LIBRARY, messages=200)
    before = _sha(src)
    if spelling == "same":
        out = str(src)
    elif spelling == "relative":
        out = str(tmp_path / "sub" / ".." / "rec.mcap")
        (tmp_path / "sub").mkdir()
    else:
        (tmp_path / "link.mcap").symlink_to(src)
        out = str(tmp_path / "link.mcap")
    res = _cli("mcap-recover", str(src), "--out", out)
    assert res.returncode == 2, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "input" in res.stderr
    assert _sha(src) == before


def test_mcap_recover_refuses_an_existing_out_without_force(tmp_path: Path) -> None:
    src = _mcap(tmp_path / "rec.mcap", mlog.LIBRARY, messages=50)
    mine = tmp_path / "mine.mcap"
    mine.write_bytes(b"a user's file")
    res = _cli("mcap-recover", str(src), "--out", str(mine))
    assert res.returncode == 2 and mine.read_bytes() == b"a user's file"
    res = _cli("mcap-recover", str(src), "--out", str(mine), "--force")
    assert res.returncode == 0, res.stderr
    assert "50 messages" in res.stdout


@pytest.mark.parametrize("content", [b"", os.urandom(4096), b"\x89MCAP0\r\n"])
def test_mcap_recover_says_when_there_is_nothing_to_recover(tmp_path: Path, content: bytes) -> None:
    src = tmp_path / "bad.mcap"
    src.write_bytes(content)
    res = _cli("mcap-recover", str(src))
    assert res.returncode == 1, (res.returncode, res.stdout, res.stderr)
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    # Nothing written: neither the default output nor a temporary file is left behind.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.mcap"]


def _floor_dir(tmp_path: Path) -> tuple[list[Path], list[Path]]:
    """A log folder with three of our own old logs (oldest first) and five user files, each
    1 MiB, some named almost like ours."""
    ours = []
    for k in range(3):
        p = _mcap(tmp_path / f"estimator-2026010{k}T000000-000.mcap", mlog.LIBRARY, pad=MIB)
        os.utime(p, (1e9 + k, 1e9 + k))
        ours.append(p)
    users = [
        _mcap(tmp_path / "estimator-handpicked-drive.mcap", mlog.LIBRARY, pad=MIB),
        _mcap(tmp_path / "estimator-20260101T000000-000.recovered.mcap", mlog.LIBRARY, pad=MIB),
        # Our name pattern, but another writer (a playback result, copied and renamed):
        _mcap(tmp_path / "estimator-20250101T000000-000.mcap", "estimator-svc playback", pad=MIB),
        tmp_path / "estimator-20250102T000000-000.mcap",  # our pattern, not an MCAP at all
        _mcap(tmp_path / "other-20250101T000000-000.mcap", mlog.LIBRARY, pad=MIB),
    ]
    users[3].write_bytes(b"x" * MIB)
    for p in users:
        os.utime(p, (1e8, 1e8))  # older than ours: first in line if they were candidates
    return ours, users


def _fake_disk(monkeypatch: pytest.MonkeyPatch, folder: Path, total_mib: float) -> None:
    def disk_usage(path: object) -> shutil._ntuple_diskusage:
        used = sum(f.stat().st_size for f in folder.iterdir())
        total = int(total_mib * MIB)
        return shutil._ntuple_diskusage(total, used, total - used)

    monkeypatch.setattr(shutil, "disk_usage", disk_usage)


def _log(folder: Path, floor_mib: float) -> dict[str, object]:
    return {"enabled": True, "directory": str(folder), "min_free_mib": floor_mib}


def test_the_log_floor_deletes_only_our_own_oldest_logs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ours, users = _floor_dir(tmp_path)
    # 8 MiB used of 12: 4 MiB free; a 5.5 MiB floor needs two of our three old logs gone
    # (the new file's header is a few hundred bytes).
    _fake_disk(monkeypatch, tmp_path, 12)
    cfg = cfg_mod.load(overrides={"log": _log(tmp_path, 5.5)}).log
    logger = mlog.McapLogger(cfg, {}, 0)
    logger.start()
    logger.finish()
    assert logger.deleted == ours[:2]
    assert ours[2].exists() and all(p.exists() for p in users)
    assert logger.files[0].exists() and logger.floor_unmet == 0


def test_a_floor_our_logs_cannot_meet_deletes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    ours, users = _floor_dir(tmp_path)
    _fake_disk(monkeypatch, tmp_path, 12)  # 4 MiB free, 3 MiB of ours: 8 MiB is out of reach
    cfg = cfg_mod.load(overrides={"log": _log(tmp_path, 8.0)}).log
    logger = mlog.McapLogger(cfg, {}, 0)
    logger.start()
    logger.finish()
    assert logger.deleted == [] and logger.floor_unmet == 1
    assert all(p.exists() for p in ours + users)
    assert "nothing deleted" in caplog.text


def test_check_config_refuses_a_floor_above_the_disk_and_unsafe_prefixes(tmp_path: Path) -> None:
    total_mib = shutil.disk_usage(tmp_path).total / MIB
    for table, key in (
        ({"min_free_mib": 2 * total_mib}, "log.min_free_mib"),
        ({"prefix": "*"}, "log.prefix"),
        ({"prefix": "../../x"}, "log.prefix"),
        ({"prefix": ".hidden"}, "log.prefix"),
    ):
        toml = tmp_path / "c.toml"
        lines = [f'directory = "{tmp_path}"', "enabled = true"]
        lines += [f"{k} = {v!r}".replace("'", '"') for k, v in table.items()]
        toml.write_text("[log]\n" + "\n".join(lines) + "\n")
        with pytest.raises(cfg_mod.ConfigError) as err:
            cfg_mod.load(toml)
        assert err.value.key == key
        res = _cli("check-config", str(toml))
        assert res.returncode == 2 and key in res.stderr


def _candump(path: Path, speed_mps: float) -> Path:
    """A short candump log of the project's vehicle speed frame at one value."""
    import can

    from estimator_svc.adapters.can.mapping import resolve, tx_message
    from estimator_svc.adapters.can.tx import FrameEncoder

    cfg = cfg_mod.load()
    mapping = resolve(cfg.can_spec())
    speed = mapping.input_message["vehicle_speed"].db
    enc = FrameEncoder(tx_message(mapping.db, speed.name, cfg.e2e))
    signal = mapping.inputs["vehicle_speed"].signal.name
    with can.CanutilsLogWriter(str(path), channel="can0") as w:
        for k in range(50):
            m = enc.frame({signal: speed_mps / mapping.inputs["vehicle_speed"].factor})
            m.timestamp = 1_700_000_000.0 + k * 0.01
            w.on_message_received(m)
    return path


def _cfg(folder: Path) -> str:
    """A playback configuration: the defaults on a bus that needs no kernel CAN."""
    path = folder / "svc.toml"
    path.write_text('[bus]\ninterface = "virtual"\n')
    return str(path)


def test_playback_keeps_same_named_inputs_apart(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = _candump(tmp_path / "a" / "drive.log", 30.0)
    b = _candump(tmp_path / "b" / "drive.log", 60.0)
    out = tmp_path / "o"
    res = _cli("playback", str(a), str(b), "--config", _cfg(tmp_path), "--out", str(out))
    assert res.returncode == 0, res.stderr
    import json

    summaries = [json.loads(p.read_text()) for p in sorted(out.glob("*/summary.json"))]
    assert sorted(s["input"] for s in summaries) == sorted([str(a), str(b)])


def test_playback_refuses_to_write_over_its_input(tmp_path: Path) -> None:
    z = tmp_path / "z"
    (z / "results").mkdir(parents=True)
    src = _mcap(z / "results" / "results.mcap", mlog.LIBRARY, messages=20)
    before = _sha(src)
    res = _cli("playback", str(src), "--config", _cfg(tmp_path), "--out", str(z))
    assert res.returncode == 2 and "input" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert _sha(src) == before


def test_playback_leaves_a_users_folder_alone(tmp_path: Path) -> None:
    log = _candump(tmp_path / "drive.log", 30.0)
    mine = tmp_path / "o" / "drive"
    mine.mkdir(parents=True)
    (mine / "summary.json").write_text("my notes")
    res = _cli("playback", str(log), "--config", _cfg(tmp_path), "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and (mine / "summary.json").read_text() == "my notes"
