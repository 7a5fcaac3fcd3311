"""Accuracy benchmark: every scenario x estimator x noise model x rate, against two bounds.

    python bench/accuracy.py [--out bench/results/accuracy.json] [--quick]
                             [--xi-filter observer|joint]

For each case it reports, per plateau (a stretch of constant xi): the median
and 95th percentile of |xi_hat - xi| / xi while xi is reported observable,
the fractions of time observable and published as valid, the settling time
after the surface change (to within 10%), the delay against the truth, the
chattering index (total variation of xi_hat per second once settled), and the
coverage of the published 90% band over the valid samples. For the noisy
cases it adds the Cramer-Rao bounds of `estimator_svc.analysis.crlb` (state at the
plateau start known, and with the initial speed and
bristle state unknown) and each error as a multiple of them. The project's
targets are then checked one by one and printed with the figures that
decide them; the whole result is written as JSON.

All cases of one scenario share one plant trajectory (100 Hz is the 1 kHz
trajectory decimated) and, per noise model, one set of measurements, so the
estimators are compared on the same data in one run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimator_svc.analysis import metrics as met  # noqa: E402
from estimator_svc.analysis.crlb import bounds_from, plateau_sensitivities  # noqa: E402
from estimator_svc.analysis.offline import build  # noqa: E402
from estimator_svc.apps.simulate import (  # noqa: E402
    estimate,
    metrics_of,
    sensor_noise,
    sensor_spec,
)
from estimator_svc.apps.strict_json import finite  # noqa: E402
from estimator_svc.core.estimator import EstimatorKind  # noqa: E402
from estimator_svc.core.params import paper_parameters  # noqa: E402
from sim_ecu.scenarios import CORE_SCENARIOS, NoiseModel, get_scenario, run_plant  # noqa: E402

RATES_HZ = (1000.0, 100.0)
NOISES = (NoiseModel.NONE, NoiseModel.REALISTIC, NoiseModel.PAPER)
ESTIMATORS = (EstimatorKind.IMPLICIT_STA, EstimatorKind.EXPLICIT_STA, EstimatorKind.SMO_LPF)
SENSITIVITY_SCENARIOS = ("paper-vs6.57",)
"""Run for the implicit STA only: the plant's tyre differs from the observer's model."""

SMALL_ERROR = 0.005
"""At 100 Hz the target is 'no more than twice the 1 kHz error'; below half a percent at
both rates the ratio of two round-off-sized numbers decides nothing, so such a pair passes."""


def _pct(x: float | None) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100.0 * x:.2f}%"


def _num(x: float | None, fmt: str = "{:.3f}") -> str:
    return "-" if x is None or not math.isfinite(x) else fmt.format(x)


def run_cases(
    scenarios: tuple[str, ...],
    estimators: tuple[EstimatorKind, ...],
    noises: tuple[NoiseModel, ...],
    rates: tuple[float, ...],
    with_bounds: bool,
    joint: bool = False,
) -> list[dict[str, object]]:
    """Run every case; returns one record per (scenario, estimator, noise, rate). With
    ``joint`` the implicit STA runs with the joint filter beside it (``xi_filter = "joint"``)."""
    cases = []
    for name in scenarios:
        sc = get_scenario(name)
        t0 = time.perf_counter()
        truth_1k = run_plant(sc, 1000.0)
        sens = plateau_sensitivities(sc, truth_1k) if with_bounds else None
        print(f"{name}: plant {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        for rate in rates:
            truth = truth_1k if rate == 1000.0 else truth_1k.decimate(int(round(1000.0 / rate)))
            for noise in noises:
                spec = sensor_spec(sc, noise, 0.05, None)
                bounds = None
                if sens is not None and noise is not NoiseModel.NONE:
                    bounds = bounds_from(sens, spec, rate)
                for kind in estimators:
                    t1 = time.perf_counter()
                    est = None
                    if joint and kind is EstimatorKind.IMPLICIT_STA:
                        est = build(
                            kind, rate, sensor_noise(sc, spec), paper_parameters(), joint=True
                        )
                    _, run = estimate(sc, truth, spec, kind, rate, est=est)
                    m = metrics_of(sc, truth, run)
                    record: dict[str, object] = {
                        "scenario": name,
                        "estimator": kind.value,
                        "xi_filter": "joint"
                        if joint and kind is EstimatorKind.IMPLICIT_STA
                        else "observer",
                        "noise": noise.value,
                        "rate_hz": rate,
                        "metrics": m.as_dict(),
                        "seconds": time.perf_counter() - t1,
                    }
                    if bounds is not None:
                        rows = []
                        for p, b in zip(m.plateaus, bounds, strict=True):
                            rows.append(
                                {
                                    **b.as_dict(),
                                    "median_over_known": None
                                    if p.median_err is None
                                    else p.median_err / b.known_state,
                                    "median_over_unknown": None
                                    if p.median_err is None
                                    else p.median_err / b.unknown_speed,
                                }
                            )
                        record["bounds"] = rows
                    cases.append(record)
    return cases


def _find(cases: list[dict[str, object]], **key: object) -> dict[str, object] | None:
    for c in cases:
        if all(c[k] == v for k, v in key.items()):
            return c
    return None


def _plateaus(case: dict[str, object]) -> list[dict[str, object]]:
    m = case["metrics"]
    assert isinstance(m, dict)
    return m["plateaus"]  # type: ignore[no-any-return]


def check_targets(cases: list[dict[str, object]]) -> list[dict[str, object]]:
    """The targets, each with the figures that decide it."""
    out: list[dict[str, object]] = []
    imp = EstimatorKind.IMPLICIT_STA.value

    def add(name: str, ok: bool, detail: str) -> None:
        out.append({"target": name, "met": bool(ok), "detail": detail})

    c = _find(cases, scenario="paper", estimator=imp, noise="none", rate_hz=1000.0)
    if c is not None:
        ps = _plateaus(c)
        meds = [p["median_err"] for p in ps]
        settles = [p["settling_s"] for p in ps[1:]]
        obs = c["metrics"]["observable_fraction"]  # type: ignore[index]
        add(
            "paper 1 kHz noise-free: median <= 2% per plateau",
            all(x is not None and x <= 0.02 for x in meds),
            "medians " + ", ".join(_pct(x) for x in meds),
        )
        add(
            "paper 1 kHz noise-free: settling <= 0.3 s after each switch",
            all(x is not None and x <= 0.3 for x in settles),
            "settling " + ", ".join(_num(x) for x in settles) + " s",
        )
        add("paper 1 kHz noise-free: observable >= 90%", obs >= 0.9, f"observable {_pct(obs)}")
    for name in ("paper", "hard-braking"):
        c = _find(cases, scenario=name, estimator=imp, noise="realistic", rate_hz=1000.0)
        if c is None or "bounds" not in c:
            continue
        ok_med, ok_p95, details = True, True, []
        for p, b in zip(_plateaus(c), c["bounds"], strict=True):  # type: ignore[arg-type]
            limit = max(0.02, 3.0 * b["known_state"])
            med, p95 = p["median_err"], p["p95_settled_err"]
            ok_med &= med is not None and med <= limit
            ok_p95 &= med is not None and p95 is not None and p95 <= 3.0 * med
            details.append(
                f"{p['label']} {_pct(med)} (limit {_pct(limit)}, p95 settled {_pct(p95)}, "
                f"p95 all {_pct(p['p95_err'])}, "
                f"{_num(b['unknown_speed'] and med / b['unknown_speed'], '{:.2f}')}x "
                "the unknown-speed bound)"
            )
        add(f"{name} realistic: median <= max(2%, 3x bound)", ok_med, "; ".join(details))
        add(f"{name} realistic: p95 (after settling) <= 3x median", ok_p95, "; ".join(details))
    c = _find(cases, scenario="paper", estimator=imp, noise="paper", rate_hz=1000.0)
    if c is not None and "bounds" in c:
        ok, details = True, []
        for p, b in zip(_plateaus(c), c["bounds"], strict=True):  # type: ignore[arg-type]
            if b["known_state"] < 0.10:
                good = p["median_err"] is not None and p["median_err"] <= 3.0 * b["known_state"]
                details.append(
                    f"{p['label']}: median {_pct(p['median_err'])} "
                    f"vs 3x bound {_pct(3 * b['known_state'])}"
                )
            else:
                good = p["valid_fraction"] < 0.5
                details.append(
                    f"{p['label']}: bound {_pct(b['known_state'])}, "
                    f"valid {_pct(p['valid_fraction'])}"
                )
            ok &= good
        add(
            "paper 5% noise: median <= 3x bound where bound < 10%, else mostly not valid",
            ok,
            "; ".join(details),
        )
    cov_rows = [c for c in cases if c["estimator"] == imp]
    worst = None
    for c in cov_rows:
        cv = c["metrics"]["coverage"]  # type: ignore[index]
        if cv is not None and (worst is None or cv < worst[0]):
            worst = (cv, c)
    if worst is not None:
        w = worst[1]
        add(
            "calibration: 90% band covers >= 85% of valid samples in every case",
            worst[0] >= 0.85,
            f"lowest {_pct(worst[0])} ({w['scenario']}, {w['noise']}, {w['rate_hz']:g} Hz)",
        )
    ratios = []
    ok_rate = True
    for c in cases:
        if c["estimator"] != imp or c["rate_hz"] != 100.0:
            continue
        k = _find(cases, scenario=c["scenario"], estimator=imp, noise=c["noise"], rate_hz=1000.0)
        if k is None:
            continue
        for p100, p1k in zip(_plateaus(c), _plateaus(k), strict=True):
            a, b = p100["median_err"], p1k["median_err"]
            if a is None or b is None:
                continue
            passed = a <= 2.0 * b or max(a, b) <= SMALL_ERROR
            ok_rate &= passed
            if not passed:
                ratios.append(
                    f"{c['scenario']}/{c['noise']}/{p100['label']}: {_pct(a)} vs {_pct(b)}"
                )
    add(
        "100 Hz error <= 2x the 1 kHz error (both <= 0.5% counts as met)",
        ok_rate,
        "exceeded: " + "; ".join(ratios) if ratios else "all plateaus",
    )
    for name in ("hard-braking", "mu-jump"):
        for c in cases:
            if c["scenario"] != name or c["estimator"] != imp or c["noise"] == "paper":
                continue
            ps = _plateaus(c)
            settle = [p["settling_s"] for p in ps]
            first = 1 if name == "mu-jump" else 0  # mu-jump's first plateau starts from rest
            ok = all(s is not None and s <= 0.5 for s in settle[first:])
            add(
                f"{name} {c['noise']} {c['rate_hz']:g} Hz: converges within 0.5 s on every surface",
                ok,
                "settling " + ", ".join(_num(s) for s in settle) + " s",
            )
    nan_cases = [c for c in cases if c["metrics"]["non_finite"]]  # type: ignore[index]
    add(
        "no NaN or Inf in any estimate",
        not [c for c in nan_cases if c["estimator"] == imp],
        "non-finite in: "
        + ", ".join(
            f"{c['estimator']}/{c['scenario']}/{c['noise']}/{c['rate_hz']:g}" for c in nan_cases
        )
        if nan_cases
        else "none",
    )
    # Fig. 5 of the paper: the paper scenario, on plateaus where both estimates converge
    # (a baseline that never settles has no meaningful delay, and is held flat by its
    # observability gate, which reads as zero chattering).
    ok_ch, ok_de, rows, compared = True, True, [], 0
    for c in cases:
        if c["estimator"] != imp or c["scenario"] != "paper":
            continue
        base = _find(
            cases,
            scenario="paper",
            estimator=EstimatorKind.SMO_LPF.value,
            noise=c["noise"],
            rate_hz=c["rate_hz"],
        )
        if base is None:
            continue
        for a, b in zip(_plateaus(c), _plateaus(base), strict=True):
            tag = f"{c['noise']}/{c['rate_hz']:g}/{a['label']}"
            if a["settling_s"] is None or b["settling_s"] is None:
                rows.append(
                    f"{tag}: not compared (settles: ours {a['settling_s'] is not None}, "
                    f"SMO {b['settling_s'] is not None})"
                )
                continue
            compared += 1
            ch_a, ch_b, d_a, d_b = (
                a["chattering_per_s"],
                b["chattering_per_s"],
                a["delay_s"],
                b["delay_s"],
            )
            if ch_a is not None and ch_b is not None:
                ok_ch &= ch_a <= ch_b / 10.0
            if d_a is not None and d_b is not None:
                ok_de &= d_a <= d_b / 3.0
            rows.append(
                f"{tag}: chatter {_num(ch_a)} vs {_num(ch_b)} /s, "
                f"delay {_num(d_a)} vs {_num(d_b)} s"
            )
    add(
        "vs SMO + Butterworth (paper scenario): chattering <= 1/10",
        ok_ch and compared > 0,
        f"{compared} plateaus where both converge; " + "; ".join(rows),
    )
    add("vs SMO + Butterworth (paper scenario): delay <= 1/3", ok_de and compared > 0, "as above")
    return out


def print_table(cases: list[dict[str, object]]) -> None:
    """One line per plateau."""
    print(
        f"{'scenario':13s} {'estimator':12s} {'noise':9s} {'rate':>5s} {'plateau':8s} "
        f"{'median':>8s} "
        f"{'p95':>8s} {'p95set':>8s} {'obs':>5s} {'valid':>5s} {'settle':>6s} {'delay':>6s} "
        f"{'chatter':>8s} {'cover':>7s} "
        f"{'/bound':>7s} {'/unkn':>6s}"
    )
    for c in cases:
        bounds = c.get("bounds") or [None] * len(_plateaus(c))
        for p, b in zip(_plateaus(c), bounds, strict=True):  # type: ignore[arg-type]
            over_k = _num(b and b["median_over_known"], "{:.1f}")
            over_u = _num(b and b["median_over_unknown"], "{:.2f}")
            print(
                f"{c['scenario']:13s} {c['estimator']:12s} {c['noise']:9s} {c['rate_hz']:5.0f} "
                f"{p['label']:8s} "
                f"{_pct(p['median_err']):>8s} {_pct(p['p95_err']):>8s} "
                f"{_pct(p['p95_settled_err']):>8s} "
                f"{p['observable_fraction']:5.2f} "
                f"{p['valid_fraction']:5.2f} {_num(p['settling_s'], '{:.2f}'):>6s} "
                f"{_num(p['delay_s'], '{:.3f}'):>6s} {_num(p['chattering_per_s'], '{:.2f}'):>8s} "
                f"{_pct(p['coverage']):>7s} {over_k:>7s} {over_u:>6s}"
            )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/accuracy.json"))
    parser.add_argument(
        "--quick", action="store_true", help="one scenario, implicit STA and SMO only, no bounds"
    )
    parser.add_argument(
        "--xi-filter",
        choices=("observer", "joint"),
        default="observer",
        help="the implicit STA's xi from its recovery (default) or the joint filter beside it",
    )
    args = parser.parse_args()
    joint = args.xi_filter == "joint"
    started = time.perf_counter()
    if args.quick:
        cases = run_cases(
            ("ice",),
            (EstimatorKind.IMPLICIT_STA, EstimatorKind.SMO_LPF),
            NOISES,
            RATES_HZ,
            False,
            joint,
        )
    else:
        cases = run_cases(CORE_SCENARIOS, ESTIMATORS, NOISES, RATES_HZ, True, joint)
        cases += run_cases(
            SENSITIVITY_SCENARIOS,
            (EstimatorKind.IMPLICIT_STA,),
            (NoiseModel.NONE, NoiseModel.REALISTIC),
            (1000.0,),
            False,
            joint,
        )
    print_table(cases)
    targets = check_targets(cases)
    print()
    for t in targets:
        print(f"[{'met' if t['met'] else 'NOT MET'}] {t['target']}: {t['detail']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "cases": cases,
        "targets": targets,
        "wall_time_s": time.perf_counter() - started,
        "met_metrics_definitions": met.__doc__,
    }
    args.out.write_text(json.dumps(finite(result), indent=1, allow_nan=False))
    print(f"\nwrote {args.out} in {time.perf_counter() - started:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
