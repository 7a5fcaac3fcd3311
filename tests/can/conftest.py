"""Shared fixtures: the default configuration's mapping and encoders for its input frames."""

from __future__ import annotations

import can
import pytest

from estimator_svc.adapters.can.mapping import Mapping, resolve, tx_message
from estimator_svc.adapters.can.tx import FrameEncoder
from estimator_svc.runtime import config as cfg_mod


@pytest.fixture(scope="session")
def default_cfg() -> cfg_mod.ServiceConfig:
    return cfg_mod.load()


@pytest.fixture(scope="session")
def mapping(default_cfg: cfg_mod.ServiceConfig) -> Mapping:
    return resolve(default_cfg.can_spec())


class InputFrames:
    """Builds protected input frames of the project's DBC, as the ECU would."""

    def __init__(self, mapping: Mapping, cfg: cfg_mod.ServiceConfig) -> None:
        self.enc = {
            name: FrameEncoder(tx_message(mapping.db, name, cfg.e2e))
            for name in ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront")
        }

    def frame(self, message: str, ts: float = 0.0, **values: float) -> can.Message:
        msg = self.enc[message].frame(values)
        msg.timestamp = ts
        return msg

    def raw_frame(self, message: str, **raw: int) -> can.Message:
        """A frame with raw signal values (no scaling, no clamping), counter and checksum."""
        enc = self.enc[message]
        spec = enc.spec
        values = {s.name: 0 for s in spec.db.signals} | raw
        prot = spec.protection
        assert prot.counter is not None and prot.checksum_fn is not None
        values[prot.counter] = enc.counter
        enc.counter = (enc.counter + 1) % (1 << prot.counter_bits)
        data = bytearray(spec.db.encode(values, scaling=False, strict=False))
        data[prot.checksum_byte] = prot.checksum_fn(data, spec.frame_id, prot.checksum_byte)
        return can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=data)

    def all(self, v_kmh: float, w_radps: float, tb_nm: float, ts: float = 0.0) -> list[can.Message]:
        return [
            self.frame("VehicleSpeed", ts, VehicleSpeed=v_kmh),
            self.frame("WheelSpeedsFront", ts, WheelSpeed_FL=w_radps, WheelSpeed_FR=w_radps),
            self.frame("BrakeTorqueFront", ts, BrakeTorque_FL=tb_nm),
        ]


@pytest.fixture
def frames(mapping: Mapping, default_cfg: cfg_mod.ServiceConfig) -> InputFrames:
    return InputFrames(mapping, default_cfg)
