"""What both command lines (``estimator-svc``, ``sim-ecu``) share: ``--version``, how loud
they log, the syslog priorities journald reads, and shell completion
(``--print-completion bash|zsh|tcsh``, by shtab).

Every sub-command takes ``--log-level LEVEL`` (any case), ``-v`` (louder, twice for debug) and
``-q`` (quieter), before or after its name. An explicit ``--log-level`` wins over ``-v``/``-q``.
Where standard error is the journal (systemd sets ``JOURNAL_STREAM`` to its device and inode),
each line starts with its priority, ``<3>`` for an error to ``<7>`` for debug, so that
``journalctl -p err`` finds the errors.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from importlib import metadata
from typing import TextIO

DISTRIBUTION = "friction-estimator"
LEVELS = ("debug", "info", "warning", "error")
PRIORITIES = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3}
"""syslog priority of each logging level (sd-daemon(3)); CRITICAL is 2."""
FORMAT = "%(levelname)s %(name)s: %(message)s"


def version() -> str:
    """The installed distribution's version ("unknown" when run from a bare source tree)."""
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return "unknown"


def _level(text: str) -> str:
    name = text.strip().lower()
    if name not in LEVELS:
        raise argparse.ArgumentTypeError(f"must be one of {', '.join(LEVELS)}, got {text!r}")
    return name


def add_common_options(
    parser: argparse.ArgumentParser,
    sub: argparse._SubParsersAction,
    defaults: dict[str, str] | None = None,
) -> None:
    """``--version``, ``--log-level``, ``-v`` and ``-q`` on ``parser`` and on every one of its
    sub-commands (call once every sub-command is added). ``defaults`` gives a sub-command a
    level other than warning (the service logs at info)."""
    text = f"{parser.prog} {version()}"
    for cmd, top in ((parser, True), *((c, False) for c in sub.choices.values())):
        cmd.add_argument("--version", action="version", version=text)
        # Given under the sub-command, its value stands; else the top level's (SUPPRESS).
        default: object = argparse.SUPPRESS if not top else None
        group = cmd.add_argument_group("logging")
        group.add_argument(
            "--log-level",
            type=_level,
            default=default,
            metavar="LEVEL",
            help=f"one of {', '.join(LEVELS)}, any case (wins over -v and -q)",
        )
        count = 0 if top else argparse.SUPPRESS
        group.add_argument(
            "-v", "--verbose", action="count", default=count, help="log more (twice: debug)"
        )
        group.add_argument(
            "-q", "--quiet", action="count", default=count, help="log less (twice: errors only)"
        )
    parser.set_defaults(_level_defaults=dict(defaults or {}))
    # Shell completion from the parser itself: eval "$(PROG --print-completion bash)".
    import shtab

    shtab.add_argument_to(parser, ["--print-completion"], help="print a shell completion script")


def parse_args(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """``parser.parse_args``, where output that a closed pipe cut short (``--help``,
    ``--print-completion`` into ``head``) ends the command quietly instead of in a traceback."""
    try:
        return parser.parse_args(argv)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        raise SystemExit(1) from None


def level_of(args: argparse.Namespace) -> int:
    """The logging level the options ask for."""
    if args.log_level is not None:
        return int(getattr(logging, args.log_level.upper()))
    named = args._level_defaults.get(getattr(args, "command", ""), "warning")
    base = LEVELS.index(named)
    index = min(max(base - args.verbose + args.quiet, 0), len(LEVELS) - 1)
    return int(getattr(logging, LEVELS[index].upper()))


def journal_is(stream: TextIO) -> bool:
    """True if ``stream`` is the journal's: ``JOURNAL_STREAM`` names its device and inode."""
    spec = os.environ.get("JOURNAL_STREAM", "")
    dev, _, ino = spec.partition(":")
    try:
        st = os.fstat(stream.fileno())
        return (st.st_dev, st.st_ino) == (int(dev), int(ino))
    except (OSError, ValueError, AttributeError):
        return False


def error_line(text: str) -> None:
    """Write one error line to standard error, with the error priority where it is the
    journal (a command's last word: a user's mistake or a fault)."""
    prefix = f"<{PRIORITIES[logging.ERROR]}>" if journal_is(sys.stderr) else ""
    sys.stderr.write(f"{prefix}{text}\n")
    sys.stderr.flush()


class JournalFormatter(logging.Formatter):
    """Each line of a record with its syslog priority in front, as journald parses it."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        prio = PRIORITIES.get(record.levelno, 2 if record.levelno > logging.ERROR else 7)
        return "\n".join(f"<{prio}>{line}" for line in text.splitlines() or [""])


def setup_logging(args: argparse.Namespace, stream: TextIO | None = None) -> int:
    """Send the process's log to standard error (or ``stream``) at the level the options ask
    for, with priorities where it is the journal; returns the level."""
    out = sys.stderr if stream is None else stream
    level = level_of(args)
    handler = logging.StreamHandler(out)
    handler.setFormatter(JournalFormatter(FORMAT) if journal_is(out) else logging.Formatter(FORMAT))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    return level
