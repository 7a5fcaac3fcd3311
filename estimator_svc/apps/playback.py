"""Re-run the service's pipeline over recorded logs, as fast as possible.

The same code as the live service runs: its receive path (decoding and
validation) and `Pipeline.step` (the observer steps), fed with the recorded frames
period by period.

* An MCAP written by the service replays exactly: each ``/loop`` record closes
  a period, and the ``/can/rx`` records logged before it are the frames that
  period drained, at the same monotonic time. The estimates come out bit for
  bit as logged (`compare_with_log` checks it).
* Any log python-can reads (candump ``.log``, ``.asc``, ``.blf``, ``.trc``, ...)
  is cut into periods of the configured length on the frames' own timestamps.
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import can

from estimator_svc.adapters.can.mapping import resolve
from estimator_svc.adapters.can.rx import InputParser
from estimator_svc.adapters.mcap_log import frame_time
from estimator_svc.apps import strict_json
from estimator_svc.errors import DEBUG_ENV, one_line
from estimator_svc.files import atomic_path
from estimator_svc.runtime.config import ServiceConfig
from estimator_svc.runtime.pipeline import PeriodResult
from estimator_svc.runtime.service import (
    DERIVED_SPEED_NOTICE,
    HealthWindow,
    TickRecord,
    build_pipeline,
    build_reader,
    derived_speed,
    service_state,
    status_every,
)

from .can_logs import LogError, Skipped, frames_of, kind_of
from .results import LogComparison, ResultSink


@dataclass
class Period:
    """One period of a recording: its time, index, periods stepped and the frames drained."""

    now_ns: int
    index: int
    periods: int
    frames: list[can.Message]
    overruns: int = 0
    """Loop overruns counted by then (a service MCAP's ``/loop``; 0 for a CAN log)."""


def _frame(d: dict[str, Any]) -> can.Message:
    ts = d["timestamp"]
    return can.Message(
        timestamp=frame_time(ts["sec"], ts["nsec"]),
        arbitration_id=d["id"],
        is_extended_id=d["is_extended"],
        is_fd=d["is_fd"],
        is_error_frame=d["is_error"],
        data=base64.b64decode(d["data"]),
    )


def received_frames(path: Path) -> Iterator[can.Message]:
    """The frames a service MCAP received (``/can/rx``), in order, with their receive times."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=["/can/rx"]):
            yield _frame(json.loads(msg.data))


def periods_from_mcap(path: Path) -> Iterator[Period]:
    """The periods of a service MCAP, in the order they ran (`LogError` where it cannot be
    read on: truncated, corrupt, or not written by the service)."""
    from mcap.reader import make_reader

    periods = 0
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            frames: list[can.Message] = []
            for _, channel, msg in reader.iter_messages(
                topics=["/can/rx", "/loop"], log_time_order=False
            ):
                d = json.loads(msg.data)
                if channel.topic == "/can/rx":
                    frames.append(_frame(d))
                else:
                    periods += 1
                    yield Period(
                        msg.log_time,
                        int(d["index"]),
                        int(d["periods"]),
                        frames,
                        int(d["overruns"]),
                    )
                    frames = []
    except Exception as exc:  # a damaged file fails in the readers' own ways: McapError,
        # a decompressor's error, a JSON or key error, struct.error, ...
        what = one_line(str(exc)) or type(exc).__name__
        raise LogError(
            f"{path.name}: unreadable MCAP after {periods} periods ({what}); "
            "if the service was killed while writing it, try estimator-svc mcap-recover"
        ) from None
    if periods == 0:
        raise LogError(f"{path.name}: no /loop periods in it (not an MCAP the service wrote)")


OUTAGE_S = 1.0
"""A silence in a CAN log longer than this is an outage: playback jumps over it (the pipeline
restarts after it, as the live service does after a stall) instead of stepping and storing
every silent period. Longer than any input's timeout, so the inputs time out first."""


MAX_STAMP_S = 9.0e9
"""Frames stamped later than this [s since the epoch, about the year 2255] are skipped: a
damaged stamp, and beyond what a nanosecond time of 64 bits (MCAP's) holds."""


@dataclass
class Timeline:
    """What a CAN log's timestamps did: silences jumped over, jumps back, frames out of order."""

    outages: int = 0
    outage_s: float = 0.0
    backward_jumps: int = 0
    reordered_frames: int = 0
    bad_timestamps: int = 0
    """Frames whose timestamp is not a time: negative, beyond `MAX_STAMP_S` or not a number
    (skipped)."""
    skipped: Skipped = field(default_factory=Skipped)
    """Lines of a candump log that are not frames."""

    def notes(self) -> list[str]:
        """One line per irregularity, for the summary and the log."""
        out = []
        if self.outages:
            out.append(
                f"{self.outages} silence(s) longer than {OUTAGE_S:g} s ({self.outage_s:.1f} s "
                "in all) played as outages: the observer restarts after each"
            )
        if self.backward_jumps:
            out.append(
                f"{self.backward_jumps} backward jump(s) of the timestamps by more than "
                f"{OUTAGE_S:g} s, each played as an outage"
            )
        if self.reordered_frames:
            out.append(f"{self.reordered_frames} frame(s) out of order, played in their period")
        if self.bad_timestamps:
            out.append(
                f"{self.bad_timestamps} frame(s) with a timestamp that is not a time "
                f"(negative, beyond {MAX_STAMP_S:.0e} s or not a number) skipped"
            )
        if self.skipped.lines:
            out.append(
                f"{self.skipped.lines} line(s) that are not CAN frames skipped, the first "
                f"at line {self.skipped.first_line}"
            )
        return out


def periods_from_can_log(
    path: Path, period_s: float, timeline: Timeline | None = None
) -> Iterator[Period]:
    """Periods of ``period_s`` on the timestamps of any log python-can reads.

    A silence longer than `OUTAGE_S` is not stepped: the next period carries the count of
    periods it spans, so the pipeline restarts as after a stall. A jump back by more than
    that starts the log's clock again where it left off, as an outage too; frames that are
    merely out of order stay in the period they arrive in. ``timeline`` counts each.
    """
    tl = timeline if timeline is not None else Timeline()
    return periods_from_frames(frames_of(path, tl.skipped), period_s, tl)


def periods_from_frames(
    reader: Iterable[can.Message], period_s: float, timeline: Timeline | None = None
) -> Iterator[Period]:
    """`periods_from_can_log` over frames from anywhere (an MCAP's received frames: how a CAN
    log exported from it plays)."""
    tl = timeline if timeline is not None else Timeline()
    period_ns = int(round(period_s * 1e9))
    outage_ns = int(round(OUTAGE_S * 1e9))
    offset = 0  # added to the log's time: jumps back keep the played time monotonic
    t0: int | None = None
    index = 0
    steps = 1  # periods the next yielded period stands for
    frames: list[can.Message] = []
    for msg in reader:
        if not 0.0 <= msg.timestamp < MAX_STAMP_S:  # nan fails this too
            tl.bad_timestamps += 1
            continue
        # On the microsecond (candump's and ASC's resolution): the same frames cut the same way
        # from any format, whatever finer digits another one kept.
        t = int(round(msg.timestamp * 1e6)) * 1000 + offset
        if t0 is None:
            t0 = t
        now = t0 + index * period_ns
        jumped = t < now - outage_ns
        if jumped:
            tl.backward_jumps += 1
            shift = now + outage_ns + period_ns - t
            offset += shift
            t += shift
        elif t < now - period_ns:
            tl.reordered_frames += 1
        if t > now + outage_ns:
            yield Period(now, index, steps, frames)
            frames = []
            skip = (t - now) // period_ns
            index += skip
            steps = skip
            if not jumped:
                tl.outages += 1
                tl.outage_s += skip * period_s
            now = t0 + index * period_ns
        while t > now:
            yield Period(now, index, steps, frames)
            frames = []
            steps = 1
            index += 1
            now = t0 + index * period_ns
        frames.append(msg)
    if t0 is not None:
        yield Period(t0 + index * period_ns, index, steps, frames)


log = logging.getLogger(__name__)


def periods_of(path: Path, period_s: float, timeline: Timeline | None = None) -> Iterator[Period]:
    """The periods of a recording, by its kind (``timeline`` counts a CAN log's
    irregularities)."""
    if path.stat().st_size == 0:
        raise LogError(f"{path.name}: empty file")
    if kind_of(path) == "mcap":
        return periods_from_mcap(path)
    return periods_from_can_log(path, period_s, timeline)


def replay_into(
    cfg: ServiceConfig,
    periods: Iterator[Period],
    sink: Callable[[list[TickRecord], int], None],
    progress: Any = None,
    on_result: Callable[[PeriodResult], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> bool:
    """Run the service's pipeline over recorded periods, handing ``sink`` each period's
    records (one per corner, in the configuration's corner order) and its time (wall clock
    for a CAN log, the logged time for a service MCAP). True if ``stop`` ended it early.

    The frames of each period go through the service's receive path and the pipeline at
    the period's time, exactly as the live loop drains and steps them (the output frames
    are not built: only the estimates matter here).

    ``progress`` is called with 1000 every 1000 periods; ``on_result`` with each period's
    whole result (its decoded inputs and ground speed too); ``stop``, if given, every 256
    periods.
    """
    mapping = resolve(cfg.can_spec())
    parser = InputParser(mapping)
    reader = build_reader(cfg, parser)
    pipeline = build_pipeline(cfg, mapping)
    every = status_every(cfg, mapping)
    window = HealthWindow()
    corners = cfg.corners
    for done, p in enumerate(periods, start=1):
        for msg in p.frames:
            parser.feed(msg, p.now_ns)
        parser.update(p.now_ns)
        result = pipeline.step(reader.read(), p.periods)
        if on_result is not None:
            on_result(result)
        bad = parser.stats.bad_frames
        degraded = window.degraded(p.overruns, bad)
        state = service_state(pipeline.started, result.inputs.valid, degraded)
        if every and p.index % every == 0:
            window.restart(p.overruns, bad)
        rows = TickRecord.rows(p.index * cfg.loop.period_s, p.periods, state, result, corners)
        sink(rows, p.now_ns)
        if progress is not None and done % 1000 == 0:
            progress(1000)
        if stop is not None and done % 256 == 0 and stop():
            return True
    st = parser.stats
    if st.frames == 0:
        raise LogError("no CAN frame in it")
    if st.frames == st.unknown_ids + st.error_frames:
        raise LogError(
            f"none of its {st.frames} frames has an ID the configuration maps "
            "(check [dbc] and [inputs] against the log: estimator-svc check-config)"
        )
    if derived_speed(pipeline):
        log.warning("%s", DERIVED_SPEED_NOTICE)
    return False


def replay(
    cfg: ServiceConfig,
    periods: Iterator[Period],
    on_result: Callable[[PeriodResult], None] | None = None,
) -> list[TickRecord]:
    """`replay_into`, with every record kept in a list (for short recordings: playback itself
    streams them to disk)."""
    records: list[TickRecord] = []
    replay_into(cfg, periods, lambda rows, _: records.extend(rows), on_result=on_result)
    return records


def compare_with_log(path: Path, records: list[TickRecord]) -> int | None:
    """Records whose replayed estimate differs from the one logged in a service MCAP, plus
    those on one side only (0: bit for bit)."""
    cmp = LogComparison(path)
    cmp.add(records)
    return cmp.finish()


def summarise(
    path: Path, cfg: ServiceConfig, sink: ResultSink, interrupted: bool = False
) -> dict[str, Any]:
    """Duration, validity, and xi/mu statistics per surface class of one played-back input:
    for its first (or only) corner at the top, and for every corner under ``per_corner``."""
    period = cfg.loop.period_s
    corners = cfg.corners
    per_corner = {c: sink.stats[c].summary(period) for c in corners}
    n = sink.stats[corners[0]].n
    out: dict[str, Any] = {
        "input": str(path),
        "periods": n,
        "duration_s": n * period,
        **per_corner[corners[0]],
    }
    if len(corners) > 1:
        out["per_corner"] = per_corner
        out["valid_fraction"] = sum(v["valid_fraction"] for v in per_corner.values()) / len(corners)
    if sink.comparison is not None:  # (not compared to the end: an interrupted replay)
        out["replay_differs_from_log"] = None if interrupted else sink.comparison.finish()
        sink.comparison.close()
    return out


CORNER_COLOURS = {"FL": "tab:blue", "FR": "tab:orange", "RL": "tab:green", "RR": "tab:purple"}


def corner_radii(cfg: ServiceConfig) -> dict[str, float]:
    """Each estimated corner's rolling radius, as the configuration says [m]."""
    if cfg.estimator.corners:
        corners = cfg.car.params.corners
        from estimator_svc.core.vehicle import CORNERS

        return {c: corners[CORNERS.index(c)].wheel_radius_m for c in cfg.corners}
    return {cfg.corners[0]: cfg.vehicle.wheel_radius_m}


def plot_report(
    path: Path, records: list[TickRecord], radii: dict[str, float], title: str = ""
) -> bool:
    """Speeds and torques, slip, xi_hat and mu_hat of every corner, each corner's valid
    stretches drawn bold over its whole trace; False (and nothing written) without matplotlib.

    Parameters
    ----------
    path : Path
        The PNG to write.
    records : list of TickRecord
        One per period and corner.
    radii : dict of str to float
        Each corner's rolling radius [m] (the slip is v - r w).
    title : str
        What was played back (the file's name if empty).
    """
    import numpy as np

    from estimator_svc.analysis.plotting import pyplot

    plt = pyplot()
    if plt is None:
        return False
    corners = list(dict.fromkeys(r.corner for r in records)) or list(radii)
    fig, axes = plt.subplots(4, 1, figsize=(11, 11), sharex=True, constrained_layout=True)
    first = [r for r in records if r.corner == corners[0]]
    t0 = np.array([r.t_s for r in first])
    v = np.array([r.v_mps for r in first])
    ax = axes[0]
    ax.plot(t0, v, color="k", lw=1.2, label="v (ground)" if len(corners) > 1 else "v")
    sigma = np.array([r.v_sigma_mps for r in first])
    if np.isfinite(sigma).any():
        ax.fill_between(t0, v - 2 * sigma, v + 2 * sigma, color="k", alpha=0.15, lw=0)
    ax2 = ax.twinx()
    for c in corners:
        rs = [r for r in records if r.corner == c]
        t = np.array([r.t_s for r in rs])
        colour = CORNER_COLOURS.get(c)
        w = np.array([r.wr_radps for r in rs])
        ax.plot(t, radii[c] * w, lw=0.6, color=colour, label=f"r w {c}")
        ax2.plot(t, [r.tb_nm for r in rs], lw=0.6, ls="--", color=colour)
        vr = np.array([r.v_mps for r in rs]) - radii[c] * w
        axes[1].plot(t, vr, lw=0.7, color=colour, label=c)
        for ax_k, name in ((axes[2], "xi"), (axes[3], "mu")):
            y = np.array([getattr(r, name) for r in rs])
            ok = np.array([r.valid for r in rs])
            ax_k.plot(t, y, lw=0.5, color=colour, alpha=0.35)
            ax_k.plot(t, np.where(ok, y, np.nan), lw=1.6, color=colour, label=f"{c} valid")
        lo = np.array([r.xi_lo for r in rs])
        hi = np.array([r.xi_hi for r in rs])
        ok = np.array([r.valid for r in rs])
        axes[2].fill_between(t, lo, hi, where=ok, color=colour, alpha=0.15, lw=0)
    ax.set_ylabel("speed [m/s]")
    ax2.set_ylabel("brake torque, dashed [N m]")
    ax.legend(loc="upper right", fontsize=8)
    axes[1].set_ylabel("slip v - r w [m/s]")
    axes[1].legend(loc="upper right", fontsize=8)
    axes[2].set_ylabel("xi_hat (band where valid)")
    axes[3].set_ylabel("mu_hat")
    axes[2].legend(loc="upper right", fontsize=8)
    axes[3].set_xlabel("time [s]")
    classes = sorted({r.surface.name.lower() for r in records if r.valid})
    fig.suptitle(f"{title or path.name}: surfaces seen {', '.join(classes) or 'none'}")
    fig.savefig(path.with_suffix(".png") if path.suffix != ".png" else path, dpi=100)
    plt.close(fig)
    return True


def truth_of(path: Path) -> Path | None:
    """The ground truth recorded with an input, by name: ``drive.log`` -> ``drive.truth.mcap``
    or ``drive.truth.csv`` beside it (what ``sim-ecu run --truth`` writes)."""
    for suffix in (".truth.mcap", ".truth.csv"):
        cand = path.with_name(path.stem + suffix)
        if cand.is_file():
            return cand
    return None


def load_truth(path: Path) -> tuple[Any, Any, Any, str]:
    """Scenario time [s], wall time [s] and xi of a recorded truth, and its scenario's name."""
    import numpy as np

    if path.suffix == ".csv":
        import csv

        with path.open() as f:
            rows = list(csv.DictReader(f))
        t = np.array([float(r["t_s"]) for r in rows])
        wall = np.array([float(r["t_wall_s"]) for r in rows])
        xi = np.array([float(r["xi"]) for r in rows])
        scenario = ""
    else:
        from mcap.reader import make_reader

        from sim_ecu.truth_log import TRUTH_TOPIC

        with path.open("rb") as f:
            reader = make_reader(f)
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            data = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[TRUTH_TOPIC])]
        t = np.array([d["t_s"] for d in data])
        wall = np.array([d["t_wall_s"] for d in data])
        xi = np.array([d["xi"] for d in data])
        scenario = meta.get("sim_ecu", {}).get("scenario", "")
    return t, wall, xi, scenario


def truth_metrics(
    truth_path: Path, records: list[TickRecord], times_ns: list[int], scenario: str = ""
) -> dict[str, Any]:
    """The core benchmark's accuracy metrics of a playback against its recorded truth."""
    import numpy as np

    from estimator_svc.analysis import metrics as met
    from estimator_svc.analysis.truth import latest_at, plateaus
    from sim_ecu.scenarios import get_scenario

    t, wall, xi_true, name = load_truth(truth_path)
    name = name or scenario
    k, before = latest_at(np.array(times_ns, dtype=float) * 1e-9, wall)

    def col(attr: str) -> Any:
        return np.array([getattr(r, attr) for r in records])[k]

    xi_hat = np.where(before, np.nan, col("xi"))
    valid = col("valid").astype(bool) & ~before
    observable = col("observable").astype(bool) & ~before
    if name:
        segs = plateaus(get_scenario(name), float(t[-1]))
    else:
        segs = [(float(t[0]), float(t[-1]), "all")]
    m = met.run_metrics(
        t, xi_true, np.nan_to_num(xi_hat), col("xi_lo"), col("xi_hi"), observable, valid, segs, 0
    )
    return {"truth": str(truth_path), "scenario": name, **m.as_dict()}


def play_one(
    path: Path,
    cfg: ServiceConfig,
    out: Path,
    bar_position: int | None = None,
    stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """Play one input back and write its estimates.csv, results.mcap, summary.json and
    report.png to out; with a recorded truth beside the input (`truth_of`), its accuracy
    metrics too.

    The estimates are written as they come (memory does not grow with the recording). If
    ``stop`` returns True, the input ends there: what played is written, finished, and the
    summary says ``"interrupted": true``.
    """
    from .progress import bar as progress_bar

    timeline = Timeline()
    truth = truth_of(path)
    created = claim_result_dir(out)
    sink = ResultSink(
        out,
        path,
        cfg.corners,
        keep_all=truth is not None,
        compare=path if kind_of(path) == "mcap" else None,
        radii=corner_radii(cfg),
    )
    bar = progress_bar(
        None,
        path.name,
        bar_position is not None,
        unit=" periods",
        unit_scale=True,
        position=bar_position,
        mininterval=0.5,
    )
    try:
        interrupted = replay_into(
            cfg, periods_of(path, cfg.loop.period_s, timeline), sink.add, bar.update, stop=stop
        )
        sink.finish()
    except BaseException as exc:
        sink.discard()
        if created:
            release_result_dir(out)
        if isinstance(exc, LogError):
            text = str(exc)
            raise LogError(text if text.startswith(path.name) else f"{path.name}: {text}") from None
        raise
    finally:
        bar.close()
    summary = summarise(path, cfg, sink, interrupted)
    if interrupted:
        summary["interrupted"] = True
    notes = timeline.notes()
    for note in notes:
        log.warning("%s: %s", path.name, note)
    summary["timeline"] = {**asdict(timeline), "notes": notes}
    if truth is not None and sink.records:
        summary["accuracy"] = truth_metrics(truth, sink.records, sink.times_ns or [])
    from estimator_svc.analysis.plotting import EXTRA_HINT, pyplot

    if pyplot() is None:
        summary["report"] = f"not drawn: matplotlib is missing ({EXTRA_HINT})"
    else:
        thinned = sink.thinned[cfg.corners[0]].stride
        title = path.name + (f" (every {thinned}th period drawn)" if thinned > 1 else "")
        with atomic_path(out / "report.png") as tmp:
            plot_report(tmp, sink.report_rows(), corner_radii(cfg), title)
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(strict_json.dumps(summary))
    return summary


class _Stop:
    """Whether the batch was asked to stop (Ctrl-C): an event shared with the worker
    processes, which ignore SIGINT themselves and end their input cleanly when it is set."""

    event: Any = None

    @classmethod
    def requested(cls) -> bool:
        return cls.event is not None and cls.event.is_set()


def _worker_init(event: Any) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _Stop.event = event


def _play_in_worker(
    args: tuple[Path, Path | None, dict[str, Any], Path, int | None],
) -> dict[str, Any]:
    from estimator_svc.runtime import config as cfg_mod

    path, cfg_path, overrides, out, bar_position = args
    if _Stop.requested():
        return {
            "input": str(path),
            "error": f"{path.name}: not played (interrupted)",
            "interrupted": True,
        }
    try:
        return play_one(
            path, cfg_mod.load(cfg_path, overrides), out, bar_position, stop=_Stop.requested
        )
    except LogError as exc:
        return {"input": str(path), "error": str(exc)}
    except OSError as exc:  # the input gone or unreadable, or a result that cannot be written
        where = f" ({exc.filename})" if exc.filename and str(exc.filename) != str(path) else ""
        text = f"{path.name}: {exc.strerror or one_line(str(exc))}{where}"
        return {"input": str(path), "error": text}
    except Exception as exc:  # a fault of ours: one line for this input, the batch plays on
        if os.environ.get(DEBUG_ENV):
            import traceback

            traceback.print_exc()
        what = f"{type(exc).__name__}: {one_line(str(exc))}"
        text = f"{path.name}: internal error ({what}); please report it"
        return {"input": str(path), "error": text}


MARKER = ".estimator-svc-playback"
"""A file playback leaves in every folder it writes results into: only such a folder (or a new
or empty one) is written into, so a rerun replaces its own results and nothing else."""


class OutputError(ValueError):
    """An output place that playback refuses (it would overwrite an input or a user's files)."""


def _check_result_dir(d: Path) -> None:
    """Refuse a result folder that is a file, or holds files playback did not write."""
    if d.exists() and not d.is_dir():
        raise OutputError(f"{d} exists and is not a folder; choose another --out")
    if d.is_dir() and not (d / MARKER).exists() and any(d.iterdir()):
        raise OutputError(f"{d} holds files playback did not write; choose another --out")


def claim_result_dir(d: Path) -> bool:
    """Make ``d`` a result folder: create it, or accept it if empty or written by playback.
    True if it was created here."""
    _check_result_dir(d)
    created = not d.exists()
    d.mkdir(parents=True, exist_ok=True)
    (d / MARKER).touch()
    return created


def release_result_dir(d: Path) -> None:
    """Remove a result folder `claim_result_dir` created, if nothing but its marker is in it."""
    (d / MARKER).unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        d.rmdir()


def claim_out_dir(d: Path) -> None:
    """Make ``d`` the output folder: it may hold anything, but a ``summary.json`` that
    playback did not write there is not replaced."""
    if d.exists() and not d.is_dir():
        raise OutputError(f"--out {d} exists and is not a folder")
    if (d / "summary.json").exists() and not (d / MARKER).exists():
        raise OutputError(f"{d / 'summary.json'} was not written by playback; choose another --out")
    d.mkdir(parents=True, exist_ok=True)
    (d / MARKER).touch()


def output_dirs(paths: list[Path], out_dir: Path) -> list[Path]:
    """One folder per input, named by its stem; inputs whose stems repeat are told apart by
    their parent folder's name, then by a number."""
    stems: dict[str, int] = {}
    for p in paths:
        stems[p.stem] = stems.get(p.stem, 0) + 1
    used: set[str] = set()
    dirs = []
    for p in paths:
        name = p.stem
        if stems[p.stem] > 1 and p.resolve().parent.name:
            name = f"{p.resolve().parent.name}-{p.stem}"
        base, n = name, 1
        while name in used:
            name = f"{base}-{n}"
            n += 1
        used.add(name)
        dirs.append(out_dir / name)
    return dirs


def check_outputs(paths: list[Path], out_dir: Path) -> list[Path]:
    """The result folders of ``paths`` under ``out_dir``; raises `OutputError` if writing them
    (or the merged summary) could touch an input: an input inside a result folder, or the
    output folder itself an input."""
    dirs = output_dirs(paths, out_dir)
    out_r = out_dir.resolve()
    for p in paths:
        pr = p.resolve()
        if pr == out_r:
            raise OutputError(f"--out {out_dir} is the input {p}")
        if pr == out_r / "summary.json":
            raise OutputError(f"the input {p} would be replaced by the merged summary.json")
        for d in dirs:
            if pr.is_relative_to(d.resolve()):
                raise OutputError(
                    f"the input {p} lies in its result folder {d}; choose another --out"
                )
    for d in dirs:
        _check_result_dir(d)
    return dirs


def play_many(
    paths: list[Path],
    cfg_path: Path | None,
    out_dir: Path,
    jobs: int,
    overrides: dict[str, Any] | None = None,
    progress: Any = None,
    scheduler: str | None = None,
    fail_fast: bool = False,
) -> list[dict[str, Any]]:
    """Play inputs back in parallel: on local processes, or on the Dask cluster whose
    scheduler address is given (its workers must see the inputs and the output folder).

    One result per input, in the inputs' order: its summary, or ``{"input", "error"}``. With
    ``fail_fast`` the inputs not yet played after the first error are not played (their
    error says so)."""
    # A bar per file under the overall one (line 0), one line per parallel slot.
    slots = max(1, jobs)
    work = [
        (p, cfg_path, overrides or {}, d, None if scheduler else 1 + i % slots)
        for i, (p, d) in enumerate(zip(paths, check_outputs(paths, out_dir), strict=True))
    ]
    results: list[dict[str, Any] | None] = [None] * len(work)

    def done(i: int, r: dict[str, Any]) -> bool:
        """Store one result; True if the batch stops here."""
        results[i] = r
        if progress is not None:
            progress(1)
        return fail_fast and "error" in r

    if scheduler is not None:
        from distributed import Client, as_completed

        with Client(scheduler) as client:
            futures = client.map(_play_in_worker, work, pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            for fut in as_completed(futures):
                if done(index[fut.key], fut.result()):
                    client.cancel(futures)
                    break
    else:
        with _stop_on_ctrl_c(parallel=jobs > 1 and len(paths) > 1) as event:
            if jobs <= 1 or len(paths) == 1:
                for i, w in enumerate(work):
                    if done(i, _play_in_worker(w)):
                        break
            else:
                _play_in_pool(work, jobs, event, done, results)
    return [
        r
        if r is not None
        else {"input": str(paths[i]), "error": f"{paths[i].name}: not played (--fail-fast)"}
        for i, r in enumerate(results)
    ]


def _play_in_pool(
    work: list[Any],
    jobs: int,
    event: Any,
    done: Callable[[int, dict[str, Any]], bool],
    results: list[dict[str, Any] | None],
) -> None:
    """Play ``work`` on ``jobs`` local processes, storing each result with ``done`` until it
    says to stop."""
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures import as_completed as completed
    from concurrent.futures.process import BrokenProcessPool

    def result(fut: Any, i: int) -> dict[str, Any]:
        try:
            r: dict[str, Any] = fut.result()
        except BrokenProcessPool:  # killed (by the OOM killer, or a user): one line an input
            name = work[i][0].name
            return {"input": str(work[i][0]), "error": f"{name}: a playback process died"}
        return r

    with ProcessPoolExecutor(max_workers=jobs, initializer=_worker_init, initargs=(event,)) as pool:
        pending = {pool.submit(_play_in_worker, w): i for i, w in enumerate(work)}
        for fut in completed(pending):
            if done(pending[fut], result(fut, pending[fut])):
                for other in pending:
                    other.cancel()
                break
    # Those already running when the batch stopped have finished: their results count.
    for fut, i in pending.items():
        if results[i] is None and not fut.cancelled():
            results[i] = result(fut, i)


@contextlib.contextmanager
def _stop_on_ctrl_c(parallel: bool) -> Iterator[Any]:
    """While inside, the first Ctrl-C asks every input to end cleanly (each writes what has
    played, and inputs not started are not played); a second one abandons the batch."""
    import multiprocessing
    import signal
    import threading

    event = multiprocessing.get_context().Event() if parallel else threading.Event()

    def on_sigint(signum: int, frame: Any) -> None:
        if event.is_set():
            raise KeyboardInterrupt
        event.set()
        log.warning("interrupted: writing what has played (Ctrl-C again to abandon it)")

    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, on_sigint) if main else None
    _Stop.event = event
    try:
        yield event
    finally:
        _Stop.event = None
        if main:
            signal.signal(signal.SIGINT, previous)


def merge_summaries(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Totals over many inputs, a row per input played, and every input that failed with its
    error."""
    summaries = [s for s in results if "error" not in s]
    total_s = sum(s["duration_s"] for s in summaries)

    def weighted(key: str) -> float:
        if total_s <= 0:
            return 0.0
        return sum(s[key] * s["duration_s"] for s in summaries) / total_s

    return {
        "inputs": len(summaries),
        "duration_s": total_s,
        "valid_fraction": weighted("valid_fraction"),
        "observable_fraction": weighted("observable_fraction"),
        "validity_gaps": sum(s["validity_gaps"]["count"] for s in summaries),
        "per_input": [
            {
                "input": s["input"],
                "duration_s": s["duration_s"],
                "valid_fraction": s["valid_fraction"],
                "surfaces": {k: v["xi"]["median"] for k, v in s["per_surface"].items()},
                **({"interrupted": True} if s.get("interrupted") else {}),
            }
            for s in summaries
        ],
        "failed": [{"input": s["input"], "error": s["error"]} for s in results if "error" in s],
        "interrupted": any(s.get("interrupted", False) for s in results),
    }
