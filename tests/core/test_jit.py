"""The compiled kernels (the joint filter's and the observer's period) and their plain-Python
fallback give the same numbers."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from estimator_svc.core import _jit
from estimator_svc.core import _observer_kernel as est_kernel
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario, run_plant
from sim_ecu.sensors import measure

# One drive through the joint filter at 1 kHz (one model step a period) and at 100 Hz (ten),
# a brake torque that ramps and a surface that the filter must find: every branch of the
# kernels (the challenger's restarts and wins, clipped states, held samples) is taken.
SCRIPT = """
import sys
import numpy as np
from estimator_svc.core import ekf, _jit
from estimator_svc.core.params import paper_parameters

p = paper_parameters()
rng = np.random.default_rng(7)
out = {"compiled": np.array(_jit.COMPILED)}
for rate in (1000.0, 100.0):
    cfg = ekf.EkfConfig(period_s=1 / rate, speed_sigma_mps=0.05, wheel_sigma_radps=0.02)
    n = int(1.5 * rate)
    t = np.arange(n) / rate
    v = 25 - 0.5 * t + 0.05 * rng.standard_normal(n)
    slip = np.where(t < 0.7, 0.05, 0.4)
    w = (25 - 0.5 * t - slip) / p.wheel_radius_m + 0.02 * rng.standard_normal(n)
    tb = 150 + 80 * np.sin(3 * t)
    state = ekf.initial_state(cfg, p, v[0], w[0], tb[0])
    for k in range(1, n):
        state, o = ekf.step(state, v[k], w[k], tb[k], cfg, p, fresh_w=bool(k % 3))
        for name, value in zip(o._fields, o):
            out.setdefault(f"{name}{int(rate)}", []).append(np.asarray(value, float)[0])
    out[f"x{int(rate)}"] = state.bank.x
    out[f"p{int(rate)}"] = state.bank.p

# The observer's period (`_observer_kernel`) for each front end and recovery, on the paper
# scenario's first 4 s (a surface change at 3 s) at 1 kHz and at 100 Hz (ten sub-steps),
# the wheel speed fresh on two periods in three: the re-run of stale periods, the block
# filter's updates and its change tests all run.
from estimator_svc.core import estimator as est_mod, observer as obs
from estimator_svc.core.design import default_noise_spec
with np.load(sys.argv[2]) as drive:
    v1k, w1k, tb1k = drive["v"], drive["w"], drive["tb"]
for kind in est_mod.EstimatorKind:
    for rate in (1000.0, 100.0):
        every = int(1000 / rate)
        v, w, tb = v1k[::every], w1k[::every], tb1k[::every]
        est = est_mod.build_estimator(est_mod.default_config(kind, rate, default_noise_spec()), p)
        key = f"{kind.value}{int(rate)}"
        st = est_mod.initial_state(est, obs.Measurement(v[0], w[0], tb[0], True))
        for k in range(1, v.size):
            st, o = est_mod.step(st, obs.Measurement(v[k], w[k], tb[k], bool(k % 3)), est)
            for name, value in zip(o.estimate._fields, o.estimate):
                out.setdefault(f"{name}-{key}", []).append(float(value))
            out.setdefault(f"x-{key}", []).append(np.asarray(o.x, float))
        out[f"state-{key}"] = st.flat
np.savez(sys.argv[1], **{k: np.asarray(v) for k, v in out.items()})
"""


def _drive(tmp_path: Path) -> Path:
    """The paper scenario's first 4 s at 1 kHz, measured with realistic noise."""
    path = tmp_path / "drive.npz"
    if not path.exists():
        sc = get_scenario("paper")
        m = measure(
            run_plant(sc, 1000.0, t_end_s=4.0), default_sensors(NoiseModel.REALISTIC), 1000.0
        )
        np.savez(path, v=m.v_mps, w=m.wr_radps, tb=m.tb_nm)
    return path


def _run(tmp_path: Path, name: str, disable: bool) -> dict[str, np.ndarray]:
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1" if disable else "0"}
    path = tmp_path / f"{name}.npz"
    cmd = [sys.executable, "-c", SCRIPT, str(path), str(_drive(tmp_path))]
    subprocess.run(cmd, env=env, check=True, timeout=600)
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def test_the_installed_package_compiles_its_kernels() -> None:
    # numba is a dependency: a slow interpreted filter in the service would be a silent
    # loss of real time (400 us a period at 1 kHz), so an installation without it fails here.
    assert _jit.COMPILED


def test_compiled_and_interpreted_kernels_agree_bit_for_bit(tmp_path: Path) -> None:
    compiled = _run(tmp_path, "compiled", disable=False)
    plain = _run(tmp_path, "plain", disable=True)
    assert compiled.pop("compiled") and not plain.pop("compiled")
    assert compiled.keys() == plain.keys()
    # Bit for bit: Numba compiles without fast-math, so the same IEEE operations in the same
    # order, and the same libm for exp, expm1, log and sqrt, give the same doubles.
    for key in compiled:
        np.testing.assert_array_equal(compiled[key], plain[key], err_msg=key)
    # The drive moved the filter: the comparison is not of two untouched priors.
    assert np.ptp(compiled["xi1000"]) > 0.1
    assert compiled["valid1000"].any()
    for key in ("implicit-sta1000", "implicit-sta100", "smo-lpf1000"):
        assert compiled[f"valid-{key}"].any(), key
    assert compiled["state-implicit-sta1000"][est_kernel.S_CHANGES] >= 1.0


# The process refuses itself executable memory that was writable (prctl PR_SET_MDWE, as
# systemd's MemoryDenyWriteExecute= does by seccomp), then builds the service's estimator.
W_X_SCRIPT = """
import ctypes, logging, sys
libc = ctypes.CDLL(None, use_errno=True)
PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1
if libc.prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0) != 0:
    sys.exit(f"prctl(PR_SET_MDWE) failed: errno {ctypes.get_errno()}")
logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
from estimator_svc.core import _jit, observer as obs, estimator as est_mod
from estimator_svc.runtime import config, service
est = service.build_estimator(config.load())
state = est_mod.initial_state(est, obs.Measurement(25.0, 83.0, 100.0, True))
state, out = est_mod.step(state, obs.Measurement(25.0, 82.9, 110.0, True), est)
print(_jit.COMPILED, out.estimate.xi > 0.0)
"""


def test_where_the_jit_is_refused_the_kernels_run_as_python_and_the_service_says_so() -> None:
    res = subprocess.run(
        [sys.executable, "-c", W_X_SCRIPT], capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["False", "True"]
    assert "the joint filter runs as plain Python" in res.stderr
