"""From the receive path's state to the pipeline's `Inputs` of a period."""

from __future__ import annotations

from estimator_svc.adapters.can.rx import InputParser

from .pipeline import Inputs

VEHICLE_SPEED = "vehicle_speed"
WHEEL_SPEED = "wheel_speed"
BRAKE = "brake"
INPUT_NAMES = (VEHICLE_SPEED, WHEEL_SPEED, BRAKE)


class InputReader:
    """Reads one period's inputs from an `InputParser`.

    The wheel speed counts as fresh when the parser holds a sample the pipeline has not been
    handed as valid yet (a sample that arrived while another input was invalid is still new
    when the inputs become valid).
    """

    def __init__(self, parser: InputParser) -> None:
        self.parser = parser
        self._seen_seq = 0

    def read(self) -> Inputs:
        p = self.parser
        valid = p.valid(VEHICLE_SPEED) and p.valid(WHEEL_SPEED) and p.valid(BRAKE)
        seq = p.seq(WHEEL_SPEED)
        fresh = seq != self._seen_seq
        if valid:
            self._seen_seq = seq
        return Inputs(p.value(VEHICLE_SPEED), p.value(WHEEL_SPEED), p.value(BRAKE), valid, fresh)

    def invalid_names(self) -> list[str]:
        """The inputs that are not valid now."""
        return [n for n in INPUT_NAMES if not self.parser.valid(n)]
