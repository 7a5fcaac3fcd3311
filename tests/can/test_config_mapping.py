"""Configuration validation and its resolution against a DBC."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from estimator_svc.adapters.can.mapping import resolve
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.config import ConfigError

# A third-party DBC: wheel speed in rpm, vehicle speed in m/s, brake as a pressure in kPa,
# a Motorola checksum byte and an XOR checksum. Nothing in it is named like ours.
OTHER_DBC = """VERSION ""

NS_ :

BS_:

BU_: ESC GW

BO_ 1200 ESP_Speeds: 8 ESC
 SG_ WhlSpd_FL : 7|16@0+ (0.1,0) [0|6000] "rpm" GW
 SG_ VehSpd : 23|16@0+ (0.01,0) [0|100] "m/s" GW
 SG_ ESP_Alive : 51|4@0+ (1,0) [0|15] "" GW
 SG_ ESP_CRC : 63|8@0+ (1,0) [0|255] "" GW

BO_ 1201 ESP_Brake: 8 ESC
 SG_ BrkPrs_FL : 0|16@1+ (0.1,0) [0|25000] "kPa" GW
 SG_ BrkPrs_Mystery : 16|16@1+ (1,0) [0|100] "furlong" GW

BO_ 1202 GW_Friction: 8 GW
 SG_ Adhesion : 0|16@1+ (0.001,0) [0|60] "" ESC
 SG_ AdhesionOk : 16|1@1+ (1,0) [0|1] "" ESC

BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 1200 5;
BA_ "GenMsgCycleTime" BO_ 1201 20;
"""

OTHER_CONFIG = """
[dbc]
files = ["other.dbc"]

[e2e]
algorithm = "none"

[e2e.messages.ESP_Speeds]
algorithm = "xor8"
counter = "ESP_Alive"
checksum = "ESP_CRC"

[inputs.vehicle_speed]
signal = "ESP_Speeds.VehSpd"

[inputs.wheel_speed]
signal = "ESP_Speeds.WhlSpd_FL"

[inputs.brake]
signal = "ESP_Brake.BrkPrs_FL"
gain_nm_per_bar = 30.0

[outputs.estimate]
message = "GW_Friction"

[outputs.estimate.signals]
xi = "Adhesion"
mu = ""
confidence = ""
observable = ""
valid = "AdhesionOk"
surface = ""
corner = ""
xi_band = ""

[outputs.status]
message = ""
"""


def _write(tmp_path: Path, text: str, dbc: str | None = OTHER_DBC) -> Path:
    if dbc is not None:
        (tmp_path / "other.dbc").write_text(dbc)
    path = tmp_path / "svc.toml"
    path.write_text(text)
    return path


def test_defaults_are_valid() -> None:
    cfg = cfg_mod.load()
    assert cfg.loop.period_ms == 1.0
    m = resolve(cfg.can_spec())
    assert {b.message for b in m.inputs.values()} == {
        "VehicleSpeed",
        "WheelSpeedsFront",
        "BrakeTorqueFront",
    }
    # Timeouts: 10 cycle times of the DBC's 1 ms.
    assert all(math.isclose(r.timeout_s, 0.010) for r in m.rx.values())


def test_a_foreign_dbc_is_mapped_by_configuration_alone(tmp_path: Path) -> None:
    cfg = cfg_mod.load(_write(tmp_path, OTHER_CONFIG))
    m = resolve(cfg.can_spec())
    assert m.inputs["wheel_speed"].factor == pytest.approx(2 * math.pi / 60)
    assert m.inputs["vehicle_speed"].factor == 1.0
    # kPa -> bar (0.01) times 30 N m/bar.
    assert m.inputs["brake"].factor == pytest.approx(0.3)
    speeds = m.input_message["wheel_speed"]
    assert speeds.protection.counter == "ESP_Alive"
    assert speeds.protection.checksum_byte == 7
    assert speeds.timeout_s == pytest.approx(0.05)
    assert m.input_message["brake"].protection.checksum is None
    assert m.estimate is not None and m.estimate.fields == {"xi": "Adhesion", "valid": "AdhesionOk"}
    assert m.status is None


@pytest.mark.parametrize(
    ("patch", "key", "reason"),
    [
        ('[loop]\nperiod_ms = "fast"', "loop.period_ms", "must be a number"),
        ("[loop]\nperiod_ms = 0.0", "loop.period_ms", "must be in"),
        # Outside 100 Hz - 1 kHz the band is not tested: refused, naming the rates it is.
        ("[loop]\nperiod_ms = 20.0", "loop.period_ms", "tested from 100 Hz to 1000 Hz"),
        ("[loop]\nperiod_ms = 0.5", "loop.period_ms", "tested from 100 Hz"),
        ("[estimator]\nvalid_half_width = 0", "estimator.valid_half_width", "must be in"),
        (
            "[estimator]\nstribeck_range_mps = [15.0, 5.0]",
            "estimator.stribeck_range_mps",
            "low <= high",
        ),
        ('[estimator]\nstribeck_range_mps = "wide"', "estimator.stribeck_range_mps", "[low, high]"),
        ("[loop]\nperoid_ms = 1.0", "loop.peroid_ms", "unknown key"),
        ("[bus]\nfd = 1", "bus.fd", "true or false"),
        ('[estimator]\nkind = "ekf"', "estimator.kind", "must be one of"),
        ('[estimator]\ncorner = "XX"', "estimator.corner", "must be one of"),
        ('[inputs.brake]\nsignal = "NoDot"', "inputs.brake.signal", "MESSAGE.SIGNAL"),
        ('[dbc]\nfiles = ["missing.dbc"]', "dbc.files", "not found"),
        ("[vehicle]\nmass_kg = -3.0", "vehicle.mass_kg", "must be in"),
        ("[loop]\ncpu_affinity = [-1]", "loop.cpu_affinity", "CPU numbers"),
        ('[zenoh]\nprefix = "a/b"', "zenoh.prefix", "one key chunk"),
        ('[zenoh]\nmode = "mesh"', "zenoh.mode", "must be one of"),
        ('[zenoh]\nlisten = "tcp/127.0.0.1:7447"', "zenoh.listen", "list of strings"),
    ],
)
def test_broken_configs_name_the_key(tmp_path: Path, patch: str, key: str, reason: str) -> None:
    with pytest.raises(ConfigError) as err:
        cfg_mod.load(_write(tmp_path, patch, dbc=None))
    assert err.value.key == key
    assert reason in err.value.reason


@pytest.mark.parametrize(
    ("patch", "key", "reason"),
    [
        ('signal = "ESP_Speeds.Nope"', "inputs.wheel_speed.signal", "not in message ESP_Speeds"),
        ('signal = "ESP_Brake.BrkPrs_Mystery"', "inputs.wheel_speed.signal", "neither an angular"),
        ('signal = "Nowhere.WhlSpd_FL"', "inputs.wheel_speed.signal", "not in the DBC"),
    ],
)
def test_mapping_errors_name_the_key(tmp_path: Path, patch: str, key: str, reason: str) -> None:
    text = OTHER_CONFIG.replace('signal = "ESP_Speeds.WhlSpd_FL"', patch)
    cfg = cfg_mod.load(_write(tmp_path, text))
    with pytest.raises(ConfigError) as err:
        resolve(cfg.can_spec())
    assert err.value.key == key
    assert reason in err.value.reason


def test_a_pressure_needs_a_gain(tmp_path: Path) -> None:
    cfg = cfg_mod.load(_write(tmp_path, OTHER_CONFIG.replace("gain_nm_per_bar = 30.0", "")))
    with pytest.raises(ConfigError, match="inputs.brake.gain_nm_per_bar: the brake signal is a"):
        resolve(cfg.can_spec())


def test_the_shipped_example_configs_are_valid(tmp_path: Path) -> None:
    config_dir = Path(__file__).resolve().parents[2] / "config"
    resolve(cfg_mod.load(config_dir / "vcan.toml").can_spec())
    (tmp_path / "my_car.dbc").write_text(OTHER_DBC)
    own = cfg_mod.load(
        config_dir / "own-car.toml", overrides={"dbc": {"files": [str(tmp_path / "my_car.dbc")]}}
    )
    m = resolve(own.can_spec())
    assert m.inputs["brake"].factor == pytest.approx(0.3)
    assert m.inputs["brake"].name == "brake" and m.input_message["brake"].timeout_s == 0.1


@pytest.mark.parametrize(
    ("dbc_edit", "config_edit", "key", "reason"),
    [
        # A cycle time at the attribute's maximum: ten of them would be an 11-minute timeout.
        (
            ('BA_ "GenMsgCycleTime" BO_ 1201 20;', 'BA_ "GenMsgCycleTime" BO_ 1201 65535;'),
            None,
            "inputs.brake.timeout_ms",
            "beyond 60 s: set inputs.brake.timeout_ms",
        ),
        # A signal factor of 0 reads every frame as 0.
        (
            ("BrkPrs_FL : 0|16@1+ (0.1,0)", "BrkPrs_FL : 0|16@1+ (0,0)"),
            None,
            "inputs.brake.signal",
            "reads as 0 whatever it carries",
        ),
        (
            None,
            ("gain_nm_per_bar = 30.0", "gain_nm_per_bar = 30.0\nscale = 0.0"),
            "inputs.brake.scale",
            "must be in (0,",  # refused by the configuration's own range already
        ),
    ],
)
def test_implausible_dbc_values_are_refused_at_check_config(
    tmp_path: Path,
    dbc_edit: tuple[str, str] | None,
    config_edit: tuple[str, str] | None,
    key: str,
    reason: str,
) -> None:
    dbc = OTHER_DBC.replace(*dbc_edit) if dbc_edit else OTHER_DBC
    text = OTHER_CONFIG.replace(*config_edit) if config_edit else OTHER_CONFIG
    assert dbc != OTHER_DBC or text != OTHER_CONFIG  # the edit took
    try:
        cfg = cfg_mod.load(_write(tmp_path, text, dbc=dbc))
        resolve(cfg.can_spec())
    except ConfigError as err:
        assert err.key == key, err
        assert reason in err.reason, err
    else:
        raise AssertionError("accepted")
