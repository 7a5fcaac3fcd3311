"""What the estimator says on the Ford Fusion 2017's real logs, clip by clip, every corner.

    python bench/fusion_report.py [--out bench/results/fusion]

Each shipped clip (data/ford-fusion-2017/) is played back with
config/ford-fusion-2017.toml exactly as `estimator-svc playback` does. There is no ground
truth of that road; what can be checked is checked:

* no unphysical value anywhere (xi <= 0, mu outside (0, 2], a band upside down), valid or not;
* where FL and FR are both valid, whether their bands overlap (one road under one axle);
* where a corner is valid, whether its friction (mu_hat plus the tyre's viscous part at its
  slip velocity) covers the friction the tyre is using, taken independently of the torque
  signals: the accelerometer's specific force times the mass (plus the drag and rolling
  resistance) over the axle's load, the driven axle carrying it in traction, the brake split
  sharing it in braking;
* where and how long each corner is valid, and, where it is observable but not valid, what
  its band says.

It writes report.png per clip (the playback report: every corner's speeds, slips, xi and mu)
and fusion.json, and prints a table per clip.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._report import finish  # noqa: E402
from estimator_svc.analysis.car_offline import runs  # noqa: E402
from estimator_svc.apps.playback import (  # noqa: E402
    corner_radii,
    periods_of,
    plot_report,
    replay,
)
from estimator_svc.core.params import GRAVITY_MPS2  # noqa: E402
from estimator_svc.core.vehicle import normal_loads_n  # noqa: E402
from estimator_svc.runtime import config as cfg_mod  # noqa: E402
from estimator_svc.runtime.pipeline import PeriodResult  # noqa: E402

DATA = ROOT / "data" / "ford-fusion-2017"
CONFIG = ROOT / "config" / "ford-fusion-2017.toml"
MIN_STRETCH_S = 0.2
"""Valid or observable stretches shorter than this are counted, not listed."""


def _stretches(mask: np.ndarray, t: np.ndarray, min_s: float) -> list[tuple[int, int]]:
    """Index ranges [a, b) of the runs of ``mask`` at least ``min_s`` long."""
    return [(a, b) for a, b in runs(mask) if t[b - 1] - t[a] >= min_s]


def used_friction_from_accel(
    cfg: cfg_mod.ServiceConfig, specific_force: np.ndarray, speed: np.ndarray, braking: np.ndarray
) -> np.ndarray:
    """Per corner (K, 4), the friction its tyre uses from the accelerometer alone [-]."""
    vp = cfg.car.params
    g = GRAVITY_MPS2
    resist = vp.air_drag_kg_per_m * speed * np.abs(speed) + vp.rolling_resistance * vp.mass_kg * g
    force = vp.mass_kg * specific_force + resist  # the tyres' total forward force [N]
    loads = np.array([normal_loads_n(vp, float(f)) for f in specific_force])
    front = cfg.car.brake_front_share
    driven = vp.driven_mask.astype(float)
    share_brake = np.array([front, front, 1.0 - front, 1.0 - front]) / 2.0
    share_drive = driven / driven.sum()
    share = np.where(braking[:, None], share_brake[None, :], share_drive[None, :])
    return np.abs(force[:, None] * share) / loads


def clip_report(path: Path, cfg: cfg_mod.ServiceConfig, out: Path) -> dict[str, Any]:
    results: list[PeriodResult] = []
    records = replay(cfg, periods_of(path, cfg.loop.period_s), on_result=results.append)
    corners = cfg.corners
    n = len(results)
    t = np.arange(n) * cfg.loop.period_s
    xi = np.array([[p.xi for p in r.estimates] for r in results])
    lo = np.array([[p.xi_lo for p in r.estimates] for r in results])
    hi = np.array([[p.xi_hi for p in r.estimates] for r in results])
    mu = np.array([[p.mu for p in r.estimates] for r in results])
    valid = np.array([[p.valid for p in r.estimates] for r in results])
    observable = np.array([[p.observable for p in r.estimates] for r in results])
    seen = np.isfinite(xi)
    unphysical = int((seen & ((xi <= 0) | ~(mu > 0) | (mu > 2.0) | ~(lo <= hi) | ~(lo > 0))).sum())
    speed = np.array([r.reference.speed_mps if r.reference else math.nan for r in results])
    force = np.array(
        [r.inputs.accel_mps2 - (r.reference.bias_mps2 if r.reference else 0.0) for r in results]
    )
    braking = np.array([float(np.sum(r.inputs.brake_nm)) > 1.0 for r in results])
    wheels = np.array([r.inputs.wheel_radps for r in results])
    radius = np.array([corner_radii(cfg)[c] for c in corners])
    slip_v = np.abs(speed[:, None] - wheels * radius[None, :])
    ok = np.isfinite(speed)
    used = np.full((n, 4), math.nan)
    used[ok] = used_friction_from_accel(cfg, force[ok], speed[ok], braking[ok])
    viscous = cfg.vehicle.lugre_viscous_s_per_m * slip_v
    per_corner = {}
    for i, c in enumerate(corners):
        v = valid[:, i]
        obs_only = observable[:, i] & ~v
        covers = (mu[:, i] + viscous[:, i] >= used[:, i])[v & ok]
        per_corner[c] = {
            "valid_s": float(v.sum() * cfg.loop.period_s),
            "valid_fraction": float(v.mean()) if n else 0.0,
            "valid_stretches": [
                {
                    "start_s": float(t[a]),
                    "end_s": float(t[b - 1]),
                    "xi_median": float(np.median(xi[a:b, i])),
                    "band_median": [float(np.median(lo[a:b, i])), float(np.median(hi[a:b, i]))],
                    "mu_median": float(np.median(mu[a:b, i])),
                }
                for a, b in _stretches(v, t, MIN_STRETCH_S)
            ],
            "observable_not_valid_stretches": [
                {
                    "start_s": float(t[a]),
                    "end_s": float(t[b - 1]),
                    "xi_median": float(np.median(xi[a:b, i])),
                    "band_median": [float(np.median(lo[a:b, i])), float(np.median(hi[a:b, i]))],
                }
                for a, b in _stretches(obs_only, t, 1.0)
            ],
            "mu_covers_used_where_valid": float(covers.mean()) if covers.size else None,
            "used_friction_p95": float(np.nanpercentile(used[:, i], 95)) if ok.any() else None,
        }
    both = valid[:, 0] & valid[:, 1]
    overlap = (lo[both, 0] <= hi[both, 1]) & (lo[both, 1] <= hi[both, 0])
    png = out / f"{path.stem}.png"
    plot_report(png, records, corner_radii(cfg), path.name)
    return {
        "clip": path.name,
        "duration_s": float(n * cfg.loop.period_s),
        "unphysical_samples": unphysical,
        "front_both_valid_s": float(both.sum() * cfg.loop.period_s),
        "front_bands_overlap_where_both_valid": float(overlap.mean()) if both.any() else None,
        "corners": per_corner,
        "report_png": str(png),
    }


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100.0 * x:.1f}%"


def print_clip(r: dict[str, Any]) -> None:
    print(
        f"\n{r['clip']} ({r['duration_s']:.1f} s): unphysical {r['unphysical_samples']}, "
        f"FL and FR both valid {r['front_both_valid_s']:.2f} s, bands overlap there "
        f"{_pct(r['front_bands_overlap_where_both_valid'])}"
    )
    for c, d in r["corners"].items():
        print(
            f"  {c}: valid {d['valid_s']:.2f} s ({_pct(d['valid_fraction'])}); mu_hat covers "
            f"the used friction {_pct(d['mu_covers_used_where_valid'])} of it; used friction "
            f"p95 {d['used_friction_p95']:.3f}"
        )
        for s in d["valid_stretches"]:
            print(
                f"      valid {s['start_s']:5.1f}-{s['end_s']:5.1f} s: xi {s['xi_median']:.2f} "
                f"[{s['band_median'][0]:.2f}, {s['band_median'][1]:.2f}], mu {s['mu_median']:.2f}"
            )
        for s in d["observable_not_valid_stretches"]:
            print(
                f"      observable, not valid {s['start_s']:5.1f}-{s['end_s']:5.1f} s: "
                f"xi {s['xi_median']:.2f} [{s['band_median'][0]:.2f}, {s['band_median'][1]:.2f}]"
            )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "fusion")
    args = parser.parse_args()
    cfg = cfg_mod.load(CONFIG)
    args.out.mkdir(parents=True, exist_ok=True)
    clips = []
    for path in sorted(DATA.glob("*.log")):
        r = clip_report(path, cfg, args.out)
        print_clip(r)
        clips.append(r)
    overlap = [c["front_bands_overlap_where_both_valid"] for c in clips]
    covers = [
        d["mu_covers_used_where_valid"]
        for c in clips
        for d in c["corners"].values()
        if d["mu_covers_used_where_valid"] is not None
    ]
    targets = {
        "no unphysical value on any clip": all(c["unphysical_samples"] == 0 for c in clips),
        "FL and FR bands overlap wherever both are valid": all(o in (None, 1.0) for o in overlap),
        "mu_hat covers the used friction wherever valid": all(x == 1.0 for x in covers),
    }
    return finish({"clips": clips}, args.out / "fusion.json", targets)


if __name__ == "__main__":
    raise SystemExit(main())
