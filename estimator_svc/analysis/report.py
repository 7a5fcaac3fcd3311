"""PNG figures of a simulated run, matching the paper's Figs. 2-5.

* fig2_states.png: the five states, true and estimated;
* fig3_error_f3.png: norm of the scaled state error, and f3 with its estimate;
* fig4_xi.png: xi and its estimate with the 90% band and validity shading,
  (a) for the run's own noise and (b) with the paper's 5% output noise;
* fig5_comparison.png: the implicit-STA estimate against the first-order SMO
  with a 5th-order Butterworth low-pass on the same measurements.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from estimator_svc.files import atomic_path  # noqa: E402
from sim_ecu.scenarios import Truth  # noqa: E402

from .offline import EstimatorRun  # noqa: E402

STATE_LABELS = ("v [m/s]", "ww [rad/s]", "wr [rad/s]", "theta [rad]", "z [m]")
STATE_SCALES = np.array([1.0, 1.0, 1.0, 1e-4, 1e-4])
"""Scales that make the state error norm of Fig. 3 dimensionless."""


def _save(fig: plt.Figure, path: Path) -> None:
    """Write a figure whole or not at all."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)


def _shade_valid(ax: plt.Axes, t: np.ndarray, valid: np.ndarray) -> None:
    """Shade the spans where the estimate is published as valid."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], valid.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="tab:green", alpha=0.08, lw=0)


def _xi_panel(ax: plt.Axes, truth: Truth, run: EstimatorRun, title: str) -> None:
    _shade_valid(ax, run.t_s, run.valid)
    ax.fill_between(
        run.t_s, run.xi_lo, run.xi_hi, color="tab:blue", alpha=0.2, lw=0, label="90% band"
    )
    ax.plot(truth.t_s, truth.xi, "k", lw=1.2, label="xi (truth)")
    ax.plot(run.t_s, run.xi, "tab:blue", lw=1.0, label="xi_hat")
    top = max(float(np.max(truth.xi)) * 1.8, 2.0)
    ax.set_ylim(0.0, top)
    ax.set_ylabel("xi [-]")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper right")


def write_figures(
    out_dir: Path,
    truth: Truth,
    run: EstimatorRun,
    run_paper_noise: EstimatorRun,
    run_smo: EstimatorRun,
    label: str,
    e1: float,
) -> list[Path]:
    """Write the four figures; return their paths (e1: E1 of the model [1/s])."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    x_true = truth.x[:, :5]

    fig, axes = plt.subplots(5, 1, figsize=(8, 10), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(truth.t_s, x_true[:, i], "k", lw=1.2, label="true")
        ax.plot(run.t_s, run.x_hat[:, i], "tab:blue", lw=0.8, ls="--", label="estimated")
        ax.set_ylabel(STATE_LABELS[i])
    axes[0].legend(fontsize=7)
    axes[0].set_title(f"Fig. 2: states ({label})", fontsize=9)
    axes[-1].set_xlabel("t [s]")
    paths.append(out_dir / "fig2_states.png")
    fig.tight_layout()
    _save(fig, paths[-1])
    plt.close(fig)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    err = np.linalg.norm((run.x_hat - x_true) / STATE_SCALES, axis=1)
    a1.semilogy(run.t_s, np.maximum(err, 1e-9), "tab:blue", lw=0.8)
    a1.set_ylabel("||e|| (scaled)")
    a1.set_title("Fig. 3a: estimation error norm (theta, z in units of 1e-4)", fontsize=9)
    a2.plot(truth.t_s, truth.f3, "k", lw=1.2, label="f3 (truth)")
    a2.plot(run.t_s, run.nu / e1, "tab:orange", lw=0.4, alpha=0.6, label="nu / E1 (raw injection)")
    a2.plot(run.t_s, run.f3_hat, "tab:blue", lw=1.0, label="f3_hat (smoothed)")
    lim = float(np.nanmax(np.abs(truth.f3))) * 1.5 + 1e-6
    a2.set_ylim(-0.2 * lim, lim)
    a2.set_ylabel("f3 [m/s]")
    a2.set_xlabel("t [s]")
    a2.legend(fontsize=7)
    a2.set_title("Fig. 3b: unknown input reconstructed from the injection", fontsize=9)
    paths.append(out_dir / "fig3_error_f3.png")
    fig.tight_layout()
    _save(fig, paths[-1])
    plt.close(fig)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    _xi_panel(a1, truth, run, f"Fig. 4a: xi, {label} (green: published as valid)")
    _xi_panel(a2, truth, run_paper_noise, "Fig. 4b: xi with the paper's 5% output noise")
    a2.set_xlabel("t [s]")
    paths.append(out_dir / "fig4_xi.png")
    fig.tight_layout()
    _save(fig, paths[-1])
    plt.close(fig)

    fig, ax = plt.subplots(1, 1, figsize=(8, 4))
    ax.plot(truth.t_s, truth.xi, "k", lw=1.2, label="xi (truth)")
    ax.plot(
        run_smo.t_s,
        run_smo.xi,
        "tab:red",
        lw=0.7,
        alpha=0.8,
        label="first-order SMO + 5th-order Butterworth",
    )
    ax.plot(run.t_s, run.xi, "tab:blue", lw=1.0, label="implicit STA + integral KF")
    ax.set_ylim(0.0, max(float(np.max(truth.xi)) * 1.8, 2.0))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("xi [-]")
    ax.set_title(f"Fig. 5: comparison on the same measurements ({label})", fontsize=9)
    ax.legend(fontsize=7)
    paths.append(out_dir / "fig5_comparison.png")
    fig.tight_layout()
    _save(fig, paths[-1])
    plt.close(fig)
    return paths
