"""The receive path: decode mapped frames and validate them the way opendbc's CANParser does.

* `framing`: per message, the frame's length, checksum and rolling counter, and how many
  frames were lost on the way;
* `values`: per signal, the DBC's invalid value, its range and finiteness;
* `plausibility`: per speed input, the gradient, stuck and wheel-versus-vehicle checks;
* `parser`: `InputParser` routes each frame through them and keeps every input's last good
  value, its freshness and its validity.
"""

from .framing import CAN_ERR_BUSOFF
from .parser import InputParser, RxStats

__all__ = ["CAN_ERR_BUSOFF", "InputParser", "RxStats"]
