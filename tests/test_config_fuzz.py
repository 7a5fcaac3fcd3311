"""Every broken configuration is refused at start-up with one line that names the key.

From two valid bases, the defaults (an empty file) and `config/own-car.toml`
(on a DBC whose names, units and protection differ from ours), the configurations below are
generated systematically and each goes through the path `check-config` and `run` take before
they open anything (`cli._load_checked`: load, resolve against the DBC, design the observer):

* every leaf key: the wrong TOML type (string, number, bool, list, table), and for numbers
  negative, zero (where zero is not documented as meaning something), huge, nan and +-inf;
* string keys: the empty string where it has no meaning, an unknown choice, names that are not
  in the DBC (message, signal, counter, checksum, output signal);
* list keys: wrong element types and values (CPU numbers, endpoints, DBC files);
* an unknown key in every table and every table misspelled;
* units the DBC gives that do not fit the input, or that nobody knows; a pressure without its
  gain, a gain without a pressure, a gain on a speed;
* cross-key conditions: status period below the loop period, a timeout below the message's
  cycle time, one signal for two fields or two inputs, an output on the counter, an output
  message that is also an input, static below Coulomb friction, an unknown e2e message, a
  parameter set for which the observer cannot be designed;
* invalid TOML, a file that is not UTF-8, a missing file, a folder.

Each must raise `ConfigError` whose key is the offending dotted path (the file itself for the
last group) and whose text is one line. `[zenoh.config]` is passed to Zenoh key by key, so
Zenoh itself judges those keys (an unknown one is refused, too). An empty file, or one holding
only comments, means "all defaults" and is valid.
"""

from __future__ import annotations

import copy
import math
import re
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from estimator_svc.apps import cli
from estimator_svc.core.params import paper_parameters
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.config import ConfigError

from .can.test_config_mapping import OTHER_DBC

ROOT = Path(__file__).resolve().parents[1]
Path_ = tuple[str, ...]

ZERO_MEANS_SOMETHING = {
    "bus.bitrate",  # leave the link's bitrate alone
    "loop.status_period_ms",  # the DBC's cycle time
    "loop.max_catch_up",
    "loop.realtime_priority",  # normal scheduling
    "log.min_free_mib",  # no free-space floor
    "plausibility.speed_margin_fraction",
    "plausibility.stuck_frames",  # off
    "plausibility.standstill_mps",
    "vehicle.air_drag_kg_per_m",
    "car.brake_front_share",  # a rear brake only
    "car.rolling_resistance",
    "car.air_drag_kg_per_m",
    "reference.independent_latency_s",  # samples that describe the car now
    "zenoh.vss_period_ms",  # every valid estimate
}
"""Numeric keys for which default.toml documents 0 as a valid setting."""

CHOICES = re.compile(
    r"bus\.interface|e2e\.algorithm|e2e\.messages\.[^.]+\.algorithm|loop\.output_worker"
    r"|estimator\.(kind|corner)|zenoh\.mode|reference\.vehicle_speed|car\.driven_axle"
    r"|log\.can_format"
)
"""String keys with a fixed set of values."""
EMPTY_IS_BROKEN = re.compile(
    CHOICES.pattern + r"|bus\.channel|inputs\.[^.]+\.signal|zenoh\.(prefix|vehicle_id)"
)
"""String keys for which the empty string means nothing (elsewhere it disables or defaults)."""
PASS_THROUGH = ("zenoh", "config")
"""Handed to Zenoh as it is: Zenoh judges its keys (see the module docstring)."""

TOO_LARGE_INT = 2**62
TOO_LARGE_FLOAT = 1e300


@dataclass(frozen=True)
class Case:
    """One broken configuration and the key its error must name ("" for the file itself)."""

    category: str
    base: str
    what: str
    key: str
    user: dict[str, Any] | None = None
    text: str | bytes | None = None
    """Raw file content instead of ``user`` (for syntax errors); None with no user: no file."""


# -- a small TOML writer (the bases and their mutations back to text) ------------------------


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml_string(key)


def _toml_string(text: str) -> str:
    """A TOML basic string: quote, backslash and control characters escaped."""
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def to_toml(tables: dict[str, Any]) -> str:
    lines: list[str] = []

    def emit(path: Path_, table: dict[str, Any]) -> None:
        if path:
            lines.append("[" + ".".join(_toml_key(p) for p in path) + "]")
        for k, v in table.items():
            if not isinstance(v, dict):
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in table.items():
            if isinstance(v, dict):
                emit((*path, k), v)

    emit((), tables)
    return "\n".join(lines) + "\n"


# -- the bases ---------------------------------------------------------------------------------


def _own_car_user() -> dict[str, Any]:
    user = tomllib.loads((ROOT / "config" / "own-car.toml").read_text())
    user["dbc"]["files"] = ["my_car.dbc"]  # beside the generated file (OTHER_DBC)
    return user


def _effective(user: dict[str, Any]) -> dict[str, Any]:
    """The merged tables, with the [vehicle] keys (all optional) filled in as leaves."""
    tables = cfg_mod.merge(cfg_mod.default_tables(), user)
    tables["vehicle"] = asdict(paper_parameters()) | tables.get("vehicle", {})
    return tables


def _leaves(tables: dict[str, Any], path: Path_ = ()) -> Iterator[tuple[Path_, Any]]:
    for k, v in tables.items():
        p = (*path, k)
        if p == PASS_THROUGH:
            continue
        if isinstance(v, dict):
            yield from _leaves(v, p)
        else:
            yield p, v


def _tables(tables: dict[str, Any], path: Path_ = ()) -> Iterator[Path_]:
    yield path
    for k, v in tables.items():
        if isinstance(v, dict) and (*path, k) != PASS_THROUGH:
            yield from _tables(v, (*path, k))


def _get(tables: dict[str, Any], path: Path_) -> Any:
    for p in path:
        tables = tables[p]
    return tables


def _with(user: dict[str, Any], path: Path_, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(user)
    t = out
    for p in path[:-1]:
        t = t.setdefault(p, {})
    t[path[-1]] = value
    return out


def _without(user: dict[str, Any], path: Path_) -> dict[str, Any]:
    out = copy.deepcopy(user)
    del _get(out, path[:-1])[path[-1]]
    return out


# -- the generator -----------------------------------------------------------------------------


def _wrong_types(value: Any) -> list[tuple[str, Any]]:
    table = {"x": 1}
    if isinstance(value, bool):
        return [("number", 1), ("string", "true"), ("list", [value]), ("table", table)]
    if isinstance(value, int):
        return [
            ("string", str(value)),
            ("bool", True),
            ("float", 1.5),
            ("list", [value]),
            ("table", table),
        ]
    if isinstance(value, float):
        return [("string", str(value)), ("bool", False), ("list", [value]), ("table", table)]
    if isinstance(value, str):
        return [("number", 5), ("bool", True), ("list", [value]), ("table", table)]
    assert isinstance(value, list), value
    return [("string", "x"), ("number", 5), ("bool", True), ("table", table)]


def _numbers(dotted: str, value: int | float) -> list[tuple[str, Any]]:
    integer = isinstance(value, int)
    out: list[tuple[str, Any]] = [
        ("negative", -1 if integer else -1.0),
        ("huge", TOO_LARGE_INT if integer else TOO_LARGE_FLOAT),
        ("nan", math.nan),
        ("inf", math.inf),
        ("-inf", -math.inf),
    ]
    if dotted not in ZERO_MEANS_SOMETHING:
        out.append(("zero", 0 if integer else 0.0))
    return out


def _strings(dotted: str, value: str, effective: dict[str, Any]) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    if EMPTY_IS_BROKEN.fullmatch(dotted):
        out.append(("empty", ""))
    if CHOICES.fullmatch(dotted):
        out.append(("unknown choice", "bogus"))
    if re.fullmatch(r"inputs\.[^.]+\.signal", dotted):
        message = value.split(".")[0]
        out += [
            ("no dot", "NoDot"),
            ("two dots", "A.B.C"),
            ("message not in the DBC", "NoSuchMessage.X"),
            ("signal not in the DBC", f"{message}.NoSuchSignal"),
        ]
    m = re.fullmatch(r"outputs\.([^.]+)\.(message|signals\.[^.]+)", dotted)
    # "" disables a frame; a car's frames are resolved only where corners are estimated.
    used = m and (m.group(1) in ("estimate", "status") or effective["estimator"]["corners"])
    if m and used and _get(effective, ("outputs", m.group(1), "message")):
        out.append(("name not in the DBC", "NoSuchName"))
    if re.fullmatch(r"e2e\.messages\.[^.]+\.(counter|checksum)", dotted):
        out.append(("signal not in the DBC", "NoSuchSignal"))
    if dotted in ("zenoh.prefix", "zenoh.vehicle_id"):
        out += [("slash", "a/b"), ("wildcard", "*")]
    return out


def _lists(dotted: str) -> list[tuple[str, Any]]:
    if dotted == "loop.cpu_affinity":
        return [
            ("negative", [-1]),
            ("huge", [1024]),
            ("twice", [0, 0]),
            ("bool", [True]),
            ("string", ["0"]),
            ("float", [1.5]),
        ]
    if dotted in ("zenoh.listen", "zenoh.connect"):
        return [("number", [5]), ("empty string", [""]), ("not an endpoint", ["localhost"])]
    if dotted == "estimator.corners":
        return [("number", [1]), ("unknown corner", ["XX"]), ("twice", ["FL", "FL"])]
    if dotted == "estimator.stribeck_range_mps":
        return [
            ("one value", [5.0]),
            ("three values", [5.0, 10.0, 15.0]),
            ("reversed", [15.0, 5.0]),
            ("zero", [0.0, 5.0]),
            ("string", ["5", "15"]),
            ("bool", [True, 15.0]),
        ]
    assert dotted == "dbc.files", dotted
    return [
        ("empty", []),
        ("missing", ["missing.dbc"]),
        ("number", [5]),
        ("a folder", ["."]),
        ("not a DBC", ["garbage.dbc"]),
        ("one frame ID twice", ["twice.dbc"]),
        ("the same file twice", ["ours.dbc", "ours.dbc"]),
    ]


def _specials(base: str) -> list[tuple[str, str, str, dict[str, Any]]]:
    """(category, what, key, user tables) beyond the per-key mutations."""
    if base == "default":
        return [
            ("unit", "vehicle speed in rad/s", "inputs.vehicle_speed.signal",
             {"inputs": {"vehicle_speed": {"signal": "WheelSpeedsFront.WheelSpeed_FR"}}}),
            ("unit", "wheel speed in N m", "inputs.wheel_speed.signal",
             {"inputs": {"wheel_speed": {"signal": "BrakeTorqueFront.BrakeTorque_FR"}}}),
            ("unit", "brake in km/h", "inputs.brake.signal",
             {"inputs": {"brake": {"signal": "VehicleSpeed.VehicleSpeed"}}}),
            ("unit", "unknown wheel speed unit", "inputs.wheel_speed.signal",
             {"dbc": {"files": ["units.dbc"]}}),
            ("unit", "unknown vehicle speed unit", "inputs.vehicle_speed.signal",
             {"dbc": {"files": ["units_v.dbc"]}}),
            ("gain", "pressure without gain", "inputs.brake.gain_nm_per_bar",
             {"inputs": {"brake": {"signal": "BrakePressure.BrakePressure_FL"}}}),
            ("gain", "gain on a torque", "inputs.brake.gain_nm_per_bar",
             {"inputs": {"brake": {"gain_nm_per_bar": 30.0}}}),
            ("gain", "gain on the wheel speed", "inputs.wheel_speed.gain_nm_per_bar",
             {"inputs": {"wheel_speed": {"gain_nm_per_bar": 30.0}}}),
            ("gain", "gain on the vehicle speed", "inputs.vehicle_speed.gain_nm_per_bar",
             {"inputs": {"vehicle_speed": {"gain_nm_per_bar": 30.0}}}),
            ("cross", "status period below the period", "loop.status_period_ms",
             {"loop": {"period_ms": 2.0, "status_period_ms": 1.0}}),
            ("cross", "timeout below the cycle time", "inputs.wheel_speed.timeout_ms",
             {"inputs": {"wheel_speed": {"timeout_ms": 0.5}}}),
            ("cross", "one signal for two fields", "outputs.estimate.signals.mu",
             {"outputs": {"estimate": {"signals": {"mu": "FrictionXi"}}}}),
            ("cross", "an output on the counter", "outputs.estimate.signals.xi",
             {"outputs": {"estimate": {"signals": {"xi": "FrictionEstimate_Counter"}}}}),
            ("cross", "one signal for two inputs", "inputs.wheel_speed.signal",
             {"inputs": {"wheel_speed": {"signal": "VehicleSpeed.VehicleSpeed"}}}),
            ("cross", "output message is an input", "outputs.status.message",
             {"outputs": {"status": {"message": "VehicleSpeed", "signals": {
                 "state": "VehicleSpeed", "loop_lag_max": "", "loop_overruns": "",
                 "input_timeouts": "", "bad_frames": ""}}}}),
            ("cross", "e2e message not in the DBC", "e2e.messages.NoSuchMessage",
             {"e2e": {"messages": {"NoSuchMessage": {"algorithm": "xor8"}}}}),
            ("cross", "checksum not a byte", "e2e.messages.VehicleSpeed.checksum",
             {"e2e": {"messages": {"VehicleSpeed": {"checksum": "VehicleSpeed"}}}}),
            ("cross", "static below Coulomb friction", "vehicle.static_friction",
             {"vehicle": {"static_friction": 0.2}}),
            ("cross", "Coulomb above static friction", "vehicle.coulomb_friction",
             {"vehicle": {"coulomb_friction": 0.6}}),
            ("cross", "stuck check too short", "plausibility.stuck_frames",
             {"plausibility": {"stuck_frames": 5}}),
            ("cross", "no observer design", "vehicle", {"vehicle": {"mass_kg": 1e-3}}),
            ("unknown key", "a key Zenoh does not know", "zenoh.config.bogus_key",
             {"zenoh": {"config": {"bogus_key": 1}}}),
        ]  # fmt: skip
    return [
        ("unit", "wheel speed in furlong", "inputs.wheel_speed.signal",
         {"inputs": {"wheel_speed": {"signal": "ESP_Brake.BrkPrs_Mystery"}}}),
        ("unit", "vehicle speed in rpm", "inputs.vehicle_speed.signal",
         {"inputs": {"vehicle_speed": {"signal": "ESP_Speeds.WhlSpd_FL"}}}),
        ("gain", "gain on a furlong", "inputs.brake.gain_nm_per_bar",
         {"inputs": {"brake": {"signal": "ESP_Brake.BrkPrs_Mystery", "gain_nm_per_bar": 3.0,
                               "timeout_ms": 100.0}}}),
        ("cross", "timeout below the cycle time", "inputs.brake.timeout_ms",
         {"inputs": {"brake": {"timeout_ms": 10.0}}}),
        ("cross", "counter not in the message", "e2e.messages.ESP_Speeds.counter",
         {"e2e": {"messages": {"ESP_Speeds": {"counter": "VehSpdX"}}}}),
    ]  # fmt: skip


def broken_cases() -> list[Case]:
    """All generated broken configurations (the files they need: `write_support_files`)."""
    cases: list[Case] = []
    for base, user in (("default", {}), ("own-car", _own_car_user())):
        eff = _effective(user)
        for path, value in _leaves(eff):
            dotted = ".".join(path)
            muts = [("type", w, v) for w, v in _wrong_types(value)]
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                muts += [("range", w, v) for w, v in _numbers(dotted, value)]
            elif isinstance(value, str):
                muts += [("value", w, v) for w, v in _strings(dotted, value, eff)]
            elif isinstance(value, list):
                muts += [("value", w, v) for w, v in _lists(dotted)]
            for category, what, bad in muts:
                cases.append(
                    Case(category, base, f"{dotted} {what}", dotted, user=_with(user, path, bad))
                )
        for path in _tables(eff):
            unknown = (*path, "bogus_key")
            cases.append(
                Case("unknown key", base, ".".join(unknown), ".".join(unknown),
                     user=_with(user, unknown, 1))
            )  # fmt: skip
            if path:
                name = path[-1][:-1] if path[-1].endswith("s") else path[-1] + "s"
                wrong = (*path[:-1], name)
                content = copy.deepcopy(_get(eff, path))
                cases.append(
                    Case("misspelled table", base, ".".join(wrong), ".".join(wrong),
                         user=_with(user, wrong, content or {"x": 1}))
                )  # fmt: skip
        for category, what, key, over in _specials(base):
            cases.append(Case(category, base, what, key, user=cfg_mod.merge(user, over)))
        gain = ("inputs", "brake", "gain_nm_per_bar")
        if base == "own-car":
            cases.append(
                Case("gain", base, "pressure without gain", ".".join(gain), _without(user, gain))
            )
    syntax = [
        "[loop\nperiod_ms = 1.0\n",
        "[loop]\nperiod_ms = \n",
        "[loop]\nperiod_ms = 1.0.0\n",
        '[bus]\nchannel = "vcan0\n',
        "[loop]\nperiod_ms = 1.0\nperiod_ms = 2.0\n",
        "[loop]\n[loop]\n",
        "period_ms 1.0\n",
        "[bus]\nfd = True\n",
    ]
    for i, text in enumerate(syntax):
        cases.append(Case("syntax", "file", f"invalid TOML {i}", "", text=text))
    cases.append(Case("syntax", "file", "not UTF-8", "", text=b'[bus]\nchannel = "\xff\xfe"\n'))
    cases.append(Case("file", "file", "missing file", ""))
    return cases


def write_support_files(folder: Path) -> None:
    """The DBC files the cases refer to, beside the configuration files."""
    ours = (cfg_mod.builtin_dbc_dir() / "friction_estimator.dbc").read_text()
    (folder / "ours.dbc").write_text(ours)
    (folder / "my_car.dbc").write_text(OTHER_DBC)
    (folder / "garbage.dbc").write_text("this is { not a DBC\n")
    wheel = ' SG_ WheelSpeed_FL : 0|16@1+ (0.005,0) [0|300] "rad/s"'
    assert wheel in ours
    (folder / "units.dbc").write_text(ours.replace(wheel, wheel.replace("rad/s", "furlong/s")))
    veh = ' SG_ VehicleSpeed : 0|16@1+ (0.01,0) [0|400] "km/h"'
    assert veh in ours
    (folder / "units_v.dbc").write_text(ours.replace(veh, veh.replace("km/h", "knots")))
    (folder / "twice.dbc").write_text(
        ours.replace("BO_ 258 WheelSpeedsRear", "BO_ 257 WheelSpeedsRear")
    )


def write_case(case: Case, folder: Path, name: str) -> Path:
    path = folder / f"{name}.toml"
    if case.user is not None:
        path.write_text(to_toml(case.user), encoding="utf-8")
    elif isinstance(case.text, bytes):
        path.write_bytes(case.text)
    elif case.text is not None:
        path.write_text(case.text, encoding="utf-8")
    return path


def refusal(path: Path) -> ConfigError | None:
    """The error of the start-up checks (`check-config`'s and `run`'s path), None if accepted."""
    try:
        cli._load_checked(path)
    except ConfigError as exc:
        return exc
    return None


# -- tests -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("configs")
    write_support_files(d)
    return d


@pytest.fixture(scope="module")
def cases() -> list[Case]:
    return broken_cases()


def test_every_vehicle_key_has_a_range_that_holds_the_paper_value() -> None:
    # A key missing from VEHICLE_RANGES would fail at load time with a KeyError.
    params = asdict(paper_parameters())
    assert set(cfg_mod.VEHICLE_RANGES) == set(params)
    for name, (lo, hi, lo_open) in cfg_mod.VEHICLE_RANGES.items():
        assert (lo < params[name] if lo_open else lo <= params[name]) and params[name] <= hi


def test_the_writer_round_trips_the_bases() -> None:
    for user in ({}, _own_car_user(), _effective(_own_car_user())):
        assert tomllib.loads(to_toml(user)) == user


@pytest.mark.parametrize("base", ["default", "own-car"])
def test_the_bases_and_an_empty_file_are_valid(folder: Path, base: str) -> None:
    # An empty file (or one with only comments) means "all defaults": valid, not an error.
    user = {} if base == "default" else _own_car_user()
    assert refusal(write_case(Case("", base, "", "", user=user), folder, f"base-{base}")) is None
    comments = folder / "comments.toml"
    comments.write_text("# nothing but a comment\n\n")
    assert refusal(comments) is None
    empty = folder / "empty.toml"
    empty.write_text("")
    assert refusal(empty) is None


def test_every_generated_broken_config_is_refused_naming_its_key(
    folder: Path, cases: list[Case]
) -> None:
    per_category: dict[str, int] = {}
    wrong: list[str] = []
    for i, case in enumerate(cases):
        per_category[case.category] = per_category.get(case.category, 0) + 1
        path = write_case(case, folder, f"case{i}")  # the "missing file" case writes nothing
        err = refusal(path)
        if err is None:
            wrong.append(f"accepted: {case.base}: {case.what}")
            continue
        text = str(err)
        if err.key != case.key or "\n" in text or not err.reason:
            wrong.append(f"{case.base}: {case.what}: expected key {case.key!r}, got {text!r}")
        elif not case.key and str(path) not in text:
            wrong.append(f"{case.what}: the message does not name the file: {text!r}")
    # The rejection rate must be 100%, each error naming the key the case broke.
    assert wrong == [], f"{len(wrong)} of {len(cases)}:\n" + "\n".join(wrong)
    # The generator covers every category (a silent empty category would prove nothing).
    assert set(per_category) == {
        "type", "range", "value", "unknown key", "misspelled table", "unit", "gain", "cross",
        "syntax", "file",
    }  # fmt: skip
    assert len(cases) >= 900


def test_a_folder_as_the_file_is_refused(folder: Path) -> None:
    err = refusal(folder)
    assert err is not None and err.key == "" and str(folder) in str(err)


def _sample(cases: list[Case], per_category: int) -> list[Case]:
    """The first cases of each category that leave the bus alone (so the run can use
    python-can's virtual bus) plus the file-level ones."""
    out: list[Case] = []
    seen: dict[str, int] = {}
    for c in cases:
        if c.key.startswith("bus"):
            continue
        if seen.get(c.category, 0) < per_category:
            seen[c.category] = seen.get(c.category, 0) + 1
            out.append(c)
    return out


def _virtual(case: Case) -> Case:
    """The case on python-can's virtual bus: if it were wrongly accepted, run would not need
    SocketCAN to show it."""
    if case.user is None:
        return case
    user = cfg_mod.merge(case.user, {"bus": {"interface": "virtual", "channel": "fuzz"}})
    return Case(case.category, case.base, case.what, case.key, user=user)


def test_check_config_and_run_exit_2_with_one_line_before_opening_anything(
    folder: Path, cases: list[Case], capsys: pytest.CaptureFixture[str], monkeypatch: Any
) -> None:
    from estimator_svc.runtime import service

    opened: list[str] = []
    monkeypatch.setattr(service, "open_bus", lambda *a, **k: opened.append("bus"))
    monkeypatch.setattr(service.Service, "open", lambda self: opened.append("service"))
    sample = _sample(cases, 4)
    assert len(sample) >= 35
    for i, case in enumerate(sample):
        path = write_case(_virtual(case), folder, f"sample{i}")
        run = ["run", "--config", str(path), "--duration", "0.1"]
        for argv in (["check-config", str(path)], run):
            assert cli.main(argv) == 2, (case.what, argv)
            out, err = capsys.readouterr()
            lines = err.splitlines()
            assert len(lines) == 1 and out == "", (case.what, argv, out, err)
            assert lines[0].startswith("estimator-svc: config error: " + case.key), lines
    assert opened == []  # nothing opened: no bus, no log, no Zenoh


def test_the_real_commands_exit_2_with_one_line(folder: Path, cases: list[Case]) -> None:
    # A few as separate processes (about 1 s of CPU each, run side by side): the exit status and
    # the whole of stderr as a user sees them, logging set-up and library warnings included.
    wanted = ("type", "unit", "syntax")
    sample = [c for c in _sample(cases, 1) if c.category in wanted]
    procs = []
    for i, case in enumerate(sample):
        path = write_case(_virtual(case), folder, f"proc{i}")
        run = ["run", "--config", str(path), "--duration", "0.1"]
        for args in (["check-config", str(path)], run):
            cmd = [sys.executable, "-m", "estimator_svc", *args]
            pipe = subprocess.PIPE
            procs.append((case, subprocess.Popen(cmd, text=True, stdout=pipe, stderr=pipe)))
    for case, p in procs:
        out, err = p.communicate(timeout=120)
        lines = err.splitlines()
        assert p.returncode == 2 and out == "" and len(lines) == 1, (case.what, out, err)
        assert lines[0].startswith("estimator-svc: config error: " + case.key), lines


# -- random mutations (hypothesis) -------------------------------------------------------------

_DEFAULT_LEAVES = [(p, v) for p, v in _leaves(_effective({}))]
_TEXT = st.text(st.characters(exclude_categories=["Cs"]), max_size=8)
_SCALARS = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    _TEXT,
)
_VALUES = st.recursive(
    _SCALARS,
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(_TEXT, inner, max_size=3)),
    max_leaves=6,
)


def _kind(v: Any) -> str:
    if isinstance(v, bool):
        return "bool"
    if isinstance(v, (int, float)):
        return "int" if isinstance(v, int) else "float"
    return type(v).__name__


def _wrong_kind(leaf: Any, value: Any) -> bool:
    """Whether ``value`` cannot stand where ``leaf`` stands (an int is a valid float)."""
    a, b = _kind(leaf), _kind(value)
    return a != b and not (a == "float" and b == "int")


@settings(max_examples=200, deadline=None)
@given(_VALUES.filter(lambda v: "nan" not in repr(v)))
def test_the_writer_round_trips_any_value(value: Any) -> None:
    # The random tests below mean what they say only if the file holds the value drawn.
    assert tomllib.loads(to_toml({"k": value})) == {"k": value}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(_DEFAULT_LEAVES), _VALUES)
def test_any_value_of_the_wrong_type_is_refused_naming_the_key(
    tmp_path_factory: pytest.TempPathFactory, leaf: tuple[Path_, Any], value: Any
) -> None:
    path, default = leaf
    if not _wrong_kind(default, value):
        return
    f = tmp_path_factory.getbasetemp() / "wrong-type.toml"
    f.write_text(to_toml(_with({}, path, value)), encoding="utf-8")
    err = refusal(f)
    assert err is not None and err.key == ".".join(path), (value, err)


_NUMERIC = [(p, v) for p, v in _DEFAULT_LEAVES if _kind(v) in ("int", "float")]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from(_NUMERIC),
    st.one_of(
        st.floats(max_value=-1e-300, allow_infinity=True),
        st.integers(max_value=-1),
        st.just(math.nan),
        st.just(math.inf),
    ),
)
def test_negative_or_non_finite_numbers_are_refused_naming_the_key(
    tmp_path_factory: pytest.TempPathFactory, leaf: tuple[Path_, Any], value: float
) -> None:
    # No numeric key of the service has a meaning for a negative, NaN or infinite value.
    path, _ = leaf
    f = tmp_path_factory.getbasetemp() / "negative.toml"
    f.write_text(to_toml(_with({}, path, value)), encoding="utf-8")
    err = refusal(f)
    assert err is not None and err.key == ".".join(path), (value, err)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200) | st.text(max_size=200))
def test_any_file_content_is_either_valid_or_one_config_error(
    tmp_path_factory: pytest.TempPathFactory, content: bytes | str
) -> None:
    f = tmp_path_factory.getbasetemp() / "random.toml"
    if isinstance(content, bytes):
        f.write_bytes(content)
    else:
        f.write_text(content, encoding="utf-8")
    err = refusal(f)  # anything but a ConfigError escapes and fails the test
    if err is not None:
        assert "\n" not in str(err) and str(err)
