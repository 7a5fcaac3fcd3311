"""``estimator-svc demo``: the simulated ECU and the service on an in-process virtual bus.

A live line shows what the service publishes (xi, mu, validity, surface) and
its loop figures; at the end a summary table scores the run against the
ECU's truth with the same metrics as ``simulate``, and ``xi.png`` plots
xi_hat against the truth with the valid stretches shaded.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from estimator_svc.apps import strict_json
from estimator_svc.files import atomic_path
from estimator_svc.runtime.service import Service, TickRecord
from sim_ecu.ecu import cached_truth
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario

from .bus_run import BusRun, run_on_virtual_bus
from .progress import Progress

LIVE_REFRESH_S = 0.2


class LiveView:
    """One status line, rewritten in place on a terminal (a line per second otherwise)."""

    def __init__(self, stream: TextIO, scenario: Any) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self.scenario = scenario
        self.last: TickRecord | None = None
        self.service: Service | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="live-view", daemon=True)

    def on_tick(self, rec: TickRecord) -> None:
        self.last = rec  # a reference swap: the service thread never waits on the view

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()

    def line(self) -> str:
        rec = self.last
        if rec is None or self.service is None:
            return "waiting for the first period..."
        loop = self.service.keeper
        truth = self.scenario.xi_at(rec.t_s)
        lat = self.service.latency_ms()
        p99 = f"{np.percentile(lat[-2000:], 99):5.2f}" if lat.size else "  -  "
        return (
            f"t {rec.t_s:5.2f} s | xi {rec.xi:6.3f} (truth {truth:5.2f}) mu {rec.mu:5.3f} "
            f"| {'VALID' if rec.valid else 'invalid'} {rec.surface.name.lower():7s} "
            f"| {rec.state.name.lower():14s} | overruns {loop.overruns} "
            f"| latency p99 {p99} ms"
        )

    def _loop(self) -> None:
        every = LIVE_REFRESH_S if self.tty else 1.0
        while not self._stop.wait(every):
            if self.tty:
                self.stream.write("\r\x1b[2K" + self.line())
            else:
                self.stream.write(self.line() + "\n")
            self.stream.flush()


def summary_rows(run: BusRun) -> list[dict[str, Any]]:
    """Per road segment: truth, median xi_hat, errors, valid fraction, settling."""
    m = run.metrics()
    rows = []
    for p in m.plateaus:
        rows.append(
            {
                "surface": p.label,
                "xi_true": p.xi,
                "median_err_pct": None if p.median_err is None else 100.0 * p.median_err,
                "valid_fraction": p.valid_fraction,
                "settling_s": p.settling_s,
            }
        )
    return rows


def plot(run: BusRun, path: Path) -> bool:
    """xi_hat against the truth, valid stretches shaded; False without matplotlib."""
    from estimator_svc.analysis.plotting import pyplot

    plt = pyplot()
    if plt is None:
        return False

    g = run.on_truth_grid()
    truth = run.ecu.truth
    n = g["t_s"].shape[0]
    fig, ax = plt.subplots(figsize=(9, 4), constrained_layout=True)
    ax.plot(g["t_s"], truth.xi[:n], "k--", lw=1.2, label="xi (truth)")
    ax.plot(g["t_s"], g["xi"], lw=1.0, label="xi_hat (estimate frames)")
    ax.fill_between(
        g["t_s"],
        0,
        1,
        where=g["valid"],
        transform=ax.get_xaxis_transform(),
        color="tab:green",
        alpha=0.12,
        lw=0,
        label="published valid",
    )
    ax.set_xlabel("time [s]")
    ax.set_ylabel("xi [-]")
    ax.set_ylim(0, max(2.0, float(np.nanmax(truth.xi[:n])) * 1.3))
    ax.set_title(f"{run.ecu.cfg.scenario.name}: over the virtual CAN bus")
    ax.legend(loc="upper right")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def run_demo(
    scenario_name: str,
    seconds: float | None,
    noise: NoiseModel,
    out_dir: Path,
    live: bool = True,
    stream: TextIO = sys.stdout,
) -> dict[str, Any]:
    """Run the demo and write summary.json and xi.png to ``out_dir``."""
    scenario = get_scenario(scenario_name)
    bar = Progress(100, live, f"plant {scenario.name} (cached after the first run)")
    try:
        truth = cached_truth(scenario, progress=bar.fraction_callback(100))
    finally:
        bar.close()
    view = LiveView(stream, scenario)

    def ready(svc: Service) -> None:
        view.service = svc

    # Ctrl-C ends the run early; the summary covers what ran.
    stop = threading.Event()  # also set by the run itself as it ends
    interrupted = threading.Event()

    def on_sigint(signum: int, frame: object) -> None:
        interrupted.set()
        stop.set()

    previous = signal.signal(signal.SIGINT, on_sigint)
    if live:
        view.start()
    t0 = time.monotonic()
    try:
        run = run_on_virtual_bus(
            scenario,
            default_sensors(noise),
            seconds,
            truth=truth,
            on_tick=view.on_tick,
            service_ready=ready,
            stop=stop,
        )
    finally:
        signal.signal(signal.SIGINT, previous)
        if live:
            view.stop()
    if interrupted.is_set():
        stream.write(f"\ninterrupted: the summary covers the first {run.duration_s:.1f} s\n")
    wall = time.monotonic() - t0
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = summary_rows(run)
    s = run.summary
    result = {
        "scenario": scenario.name,
        "noise": noise.value,
        "seconds": run.duration_s,
        "wall_s": wall,
        "estimate_frames": run.estimate_frames,
        "plateaus": rows,
        "service": s,
        "interrupted": interrupted.is_set(),
    }
    with atomic_path(out_dir / "summary.json") as tmp:
        tmp.write_text(strict_json.dumps(result))
    with atomic_path(out_dir / "xi.png") as tmp:
        drawn = plot(run, tmp)
    if not drawn:
        from estimator_svc.analysis.plotting import EXTRA_HINT

        stream.write(f"xi.png not drawn: matplotlib is missing ({EXTRA_HINT})\n")
    _print_summary(result, out_dir, stream)
    return result


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _print_summary(result: dict[str, Any], out_dir: Path, stream: TextIO) -> None:
    s = result["service"]
    loop = s["loop"]
    w = stream.write
    w(
        f"\n{result['scenario']} over the virtual bus, {result['seconds']:.1f} s, "
        f"noise {result['noise']}\n"
    )
    w(f"{'surface':8s} {'xi':>5s} {'median err':>11s} {'valid':>6s} {'settling':>9s}\n")
    for r in result["plateaus"]:
        w(
            f"{r['surface']:8s} {r['xi_true']:5.2f} {_fmt(r['median_err_pct'], '10.2f')}% "
            f"{100 * r['valid_fraction']:5.1f}% {_fmt(r['settling_s'], '8.2f')}s\n"
        )
    lat = s.get("latency_ms", {})
    w(
        f"estimate frames {result['estimate_frames']}, loop overruns {loop['overruns']:.0f}, "
        f"lateness p50/p99/max {loop['lateness_p50_us']:.0f}/{loop['lateness_p99_us']:.0f}/"
        f"{loop['lateness_max_us']:.0f} us, latency p50/p99 "
        f"{_fmt(lat.get('p50'), '.2f')}/{_fmt(lat.get('p99'), '.2f')} ms\n"
    )
    rx = s["rx"]
    w(
        f"frames received {rx['frames']}, bad {rx['bad_frames']}, timeouts {rx['timeouts']}; "
        f"wrote {out_dir / 'summary.json'} and {out_dir / 'xi.png'}\n"
    )
