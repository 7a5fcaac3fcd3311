"""Cramer-Rao lower bounds on xi over a plateau, from the plant's output sensitivities.

For a plateau [t0, t1) the plant is re-run from its state at t0 with xi
perturbed (and, for the second bound, with the initial vehicle speed and
bristle state perturbed); the sampled outputs y = [v, wr] give the
sensitivities S_k = dy_k / dtheta by finite differences, and with the
measurement noise covariance R_k the Fisher information is
``F = sum_k S_k^T R_k^-1 S_k``.

* ``known_state``: theta = xi only, the state at t0 known exactly. It is
  optimistic, because it hands the estimator
  the vehicle speed at t0.
* ``unknown_speed``: theta = (xi, v(t0), z(t0)), the bound on xi with the
  initial speed and bristle state as nuisance parameters, [F^-1]_xixi. On a
  dry road at low slip xi shows mainly through the slip level, so not
  knowing v(t0) to better than the speed sensor allows costs a factor of
  ten or more there.

Noise covariances: ``realistic`` uses the sensors' standard deviations with
the DBC's quantisation; ``paper`` uses (level y)^2 / 3 per sample (uniform
+/- level multiplicative).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np

from sim_ecu.plant import PlantState
from sim_ecu.plant import initial_state as plant_initial_state
from sim_ecu.scenarios import NoiseModel, Scenario, SensorSpec, Truth, run_plant
from sim_ecu.sensors import sensor_sigmas

XI_STEP = 1e-3
"""Relative perturbation of xi for the finite differences [-]."""
SPEED_STEP_MPS = 1e-3
"""Perturbation of the initial speed [m/s]."""
BRISTLE_STEP_M = 1e-6
"""Perturbation of the initial bristle state [m]."""
CRB_INTERNAL_STEP_S = 2e-4
"""Integrator step of the perturbed runs [s]; differences share the same steps."""
TYRE_STEPS = (("drag_kg_per_m", 1e-3), ("stribeck_mps", 1e-2))
"""The plant parameters a user does not know, and their perturbations [kg/m, m/s]."""


@dataclass(frozen=True)
class PlateauBound:
    """Relative standard deviations of the two bounds on one plateau."""

    label: str
    start_s: float
    end_s: float
    xi: float
    rate_hz: float
    noise: str
    known_state: float
    unknown_speed: float

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form."""
        return asdict(self)


def _noise_variances(spec: SensorSpec, y: np.ndarray) -> np.ndarray:
    """Per-sample variances of [v, wr], shape (K, 2)."""
    if spec.model is NoiseModel.PAPER:
        return (spec.level * y) ** 2 / 3.0
    sv, sw = sensor_sigmas(spec, 0.0, 0.0)
    return np.broadcast_to(np.array([sv * sv, sw * sw]), y.shape)


def _outputs(truth: Truth) -> np.ndarray:
    return truth.x[:, [PlantState.V, PlantState.WR]]


@dataclass(frozen=True)
class PlateauSensitivity:
    """Outputs and their sensitivities over one plateau, sampled at 1 kHz."""

    label: str
    start_s: float
    end_s: float
    xi: float
    y: np.ndarray
    """Nominal outputs [v, wr], shape (K, 2)."""
    sens: np.ndarray
    """d y / d (xi, v0, z0), shape (K, 2, 3)."""


def plateau_sensitivities(scenario: Scenario, truth_1khz: Truth) -> list[PlateauSensitivity]:
    """Finite-difference output sensitivities on every plateau of a scenario (plant runs)."""
    base_rate = 1.0 / float(truth_1khz.t_s[1] - truth_1khz.t_s[0])
    starts = [seg.start_s for seg in scenario.road]
    ends = starts[1:] + [scenario.duration_s]
    out = []
    for seg, t0, t1 in zip(scenario.road, starts, ends, strict=True):
        k0 = int(round(t0 * base_rate))
        q0 = truth_1khz.x[k0].copy()

        def run(
            xi_scale: float = 1.0,
            dv: float = 0.0,
            dz: float = 0.0,
            q0: np.ndarray = q0,
            t0: float = t0,
            t1: float = t1,
        ) -> np.ndarray:
            q = q0.copy()
            q[PlantState.V] += dv
            q[PlantState.Z] += dz
            tr = run_plant(
                scenario,
                base_rate,
                CRB_INTERNAL_STEP_S,
                t0,
                t1,
                q,
                xi_override=lambda t: scenario.xi_at(t) * xi_scale,
            )
            return _outputs(tr)[1:]

        y0 = run()
        s_xi = (run(1.0 + XI_STEP) - y0) / (XI_STEP * seg.xi)
        s_v = (run(dv=SPEED_STEP_MPS) - y0) / SPEED_STEP_MPS
        s_z = (run(dz=BRISTLE_STEP_M) - y0) / BRISTLE_STEP_M
        out.append(
            PlateauSensitivity(seg.label, t0, t1, seg.xi, y0, np.stack([s_xi, s_v, s_z], axis=-1))
        )
    return out


def bounds_from(
    sens: list[PlateauSensitivity], spec: SensorSpec, rate_hz: float
) -> list[PlateauBound]:
    """Both bounds per plateau for a noise model and a measurement rate dividing 1 kHz."""
    if spec.model is NoiseModel.NONE:
        raise ValueError("a Cramer-Rao bound needs a noise model")
    every = int(round(1000.0 / rate_hz))
    bounds = []
    for p in sens:
        y = p.y[every - 1 :: every]
        s = p.sens[every - 1 :: every]
        var = _noise_variances(spec, y)
        fisher = np.einsum("koi,ko,koj->ij", s, 1.0 / var, s)
        known = 1.0 / math.sqrt(fisher[0, 0]) / p.xi
        try:
            unknown = math.sqrt(max(float(np.linalg.inv(fisher)[0, 0]), 0.0)) / p.xi
        except np.linalg.LinAlgError:
            unknown = math.inf
        bounds.append(
            PlateauBound(
                p.label, p.start_s, p.end_s, p.xi, rate_hz, spec.model.value, known, unknown
            )
        )
    return bounds


def plateau_bounds(
    scenario: Scenario, truth_1khz: Truth, spec: SensorSpec, rate_hz: float
) -> list[PlateauBound]:
    """Both bounds on every plateau of a scenario.

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    truth_1khz : Truth
        The nominal trajectory sampled at 1 kHz (starting states of the plateaus).
    spec : SensorSpec
        Noise model for R (must not be `NoiseModel.NONE`).
    rate_hz : float
        Measurement rate of the estimator; must divide 1000 Hz.
    """
    return bounds_from(plateau_sensitivities(scenario, truth_1khz), spec, rate_hz)


@dataclass(frozen=True)
class CausalSensitivity:
    """A whole run's outputs and their sensitivities, from its start, at 1 kHz."""

    t_s: np.ndarray
    """Sample times (K,) [s]."""
    y: np.ndarray
    """Nominal outputs [v, wr] (K, 2)."""
    sens: np.ndarray
    """d y / d (xi_1 .. xi_P, v0, z0), (K, 2, P + 2): each plateau's xi over its own span."""
    plateaus: tuple[tuple[str, float, float, float], ...]
    """(label, start, end, xi) of each plateau."""
    tyre: np.ndarray | None = None
    """d y / d (air drag, Stribeck velocity), (K, 2, 2), if asked for."""


def causal_sensitivities(scenario: Scenario, tyre: bool = False) -> CausalSensitivity:
    """Finite-difference sensitivities of a run's outputs to every plateau's xi and to the
    run's initial speed and bristle state (P + 3 plant runs from the start); with ``tyre``,
    to the plant's air drag and Stribeck velocity too (two runs more)."""
    base_rate = 1000.0
    starts = [seg.start_s for seg in scenario.road]
    ends = starts[1:] + [scenario.duration_s]

    def run(
        xi_of: Callable[[float], float] | None = None,
        dv: float = 0.0,
        dz: float = 0.0,
        plant: Scenario = scenario,
    ) -> np.ndarray:
        # The car rolls freely at an unknown speed: its wheels with it.
        state = np.array(
            plant_initial_state(scenario.initial_speed_mps + dv, scenario.plant_params()),
            dtype=float,
        )
        state[PlantState.Z] += dz
        tr = run_plant(plant, base_rate, CRB_INTERNAL_STEP_S, state0=state, xi_override=xi_of)
        return _outputs(tr)[1:]

    y0 = run()
    cols = []
    for seg, t0, t1 in zip(scenario.road, starts, ends, strict=True):

        def xi_of(t: float, t0: float = t0, t1: float = t1) -> float:
            x = scenario.xi_at(t)
            return x * (1.0 + XI_STEP) if t0 <= t < t1 else x

        cols.append((run(xi_of) - y0) / (XI_STEP * seg.xi))
    cols.append((run(dv=SPEED_STEP_MPS) - y0) / SPEED_STEP_MPS)
    cols.append((run(dz=BRISTLE_STEP_M) - y0) / BRISTLE_STEP_M)
    t = (np.arange(y0.shape[0]) + 1) / base_rate
    plateaus = tuple(
        (seg.label, t0, t1, seg.xi) for seg, t0, t1 in zip(scenario.road, starts, ends, strict=True)
    )
    tyre_sens = None
    if tyre:
        # The same start as the nominal run (the plant's own parameters set it), a changed plant.
        base = asdict(scenario.plant_params())
        tyre_cols = []
        for name, step in TYRE_STEPS:
            changed = {**dict(scenario.plant_changes), name: base[name] + step}
            other = replace(scenario, plant_changes=tuple(changed.items()))
            tyre_cols.append((run(plant=other) - y0) / step)
        tyre_sens = np.stack(tyre_cols, axis=-1)
    return CausalSensitivity(t, y0, np.stack(cols, axis=-1), plateaus, tyre_sens)


def causal_bounds(
    sens: CausalSensitivity,
    spec: SensorSpec,
    rate_hz: float,
    earlier_known: bool = False,
    tyre_prior_sd: tuple[float, float] | None = None,
) -> list[float]:
    """The causal bound on each plateau's xi, relative [-]: every sample from the run's start
    to the plateau's end at ``rate_hz`` (dividing 1 kHz), the run's initial speed and bristle
    state unknown, and the earlier plateaus' xi unknown too unless ``earlier_known``.

    With ``tyre_prior_sd`` (standard deviations of the air drag [kg/m] and the Stribeck
    velocity [m/s] about their true values; needs ``causal_sensitivities(..., tyre=True)``)
    those two are unknown too, known only to that spread before the data: the Bayesian
    (van Trees) form, the Fisher information plus the prior's. Without the prior the data of
    one gentle plateau barely separate the Stribeck velocity from xi, and the bound would
    charge for values of it far outside any tyre's."""
    if spec.model is NoiseModel.NONE:
        raise ValueError("a Cramer-Rao bound needs a noise model")
    every = int(round(1000.0 / rate_hz))
    t = sens.t_s[every - 1 :: every]
    y = sens.y[every - 1 :: every]
    s = sens.sens[every - 1 :: every]
    var = _noise_variances(spec, y)
    n_p = len(sens.plateaus)
    prior_info: list[float] = []
    if tyre_prior_sd is not None:
        if sens.tyre is None:
            raise ValueError("a tyre prior needs causal_sensitivities(..., tyre=True)")
        s = np.concatenate([s, sens.tyre[every - 1 :: every]], axis=-1)
        prior_info = [1.0 / (sd * sd) for sd in tyre_prior_sd]
    extra = [n_p + 2 + k for k in range(len(prior_info))]
    out = []
    for j, (_, _, t1, xi) in enumerate(sens.plateaus):
        upto = t <= t1 + 0.5 / rate_hz
        first = j if earlier_known else 0
        cols = [*range(first, j + 1), n_p, n_p + 1, *extra]
        sj = s[upto][:, :, cols]
        fisher = np.einsum("koi,ko,koj->ij", sj, 1.0 / var[upto], sj)
        for k, info in enumerate(prior_info):
            i = len(cols) - len(prior_info) + k
            fisher[i, i] += info
        try:
            inv = np.linalg.inv(fisher)
            out.append(math.sqrt(max(float(inv[j - first, j - first]), 0.0)) / xi)
        except np.linalg.LinAlgError:
            out.append(math.inf)
    return out
