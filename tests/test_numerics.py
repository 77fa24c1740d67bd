"""sprayswarm.numerics: the record of what a run's bits depend on, and the environment that makes
a new process on this machine take a recorded run's numpy SIMD targets (real subprocesses)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from sprayswarm.numerics import mismatch, numeric_platform, numerics_line, reproduce_env

PROBE = ("import json, numpy as np\n"
         "from sprayswarm.numerics import numeric_platform\n"
         "x = np.linspace(-30.0, 0.0, 20001)\n"
         "print(json.dumps({'numerics': numeric_platform(), 'exp': np.exp(x).tobytes().hex()}))\n")


def _probe(env_extra: dict) -> dict:
    r = subprocess.run([sys.executable, "-c", PROBE], env={**os.environ, **env_extra},
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "NPY_DISABLE_CPU_FEATURES" not in r.stderr, r.stderr  # numpy accepted every name
    return json.loads(r.stdout)


def test_the_record_names_what_bits_depend_on():
    rec = numeric_platform()
    assert rec["numpy"] and rec["machine"]
    assert set(rec["numpy_simd"]) <= set(rec["numpy_simd_built"])
    assert json.loads(json.dumps(rec)) == rec
    assert mismatch(rec) is None and reproduce_env(rec) == {}
    line = numerics_line(rec)
    assert rec["numpy"] in line and all(t in line for t in rec["numpy_simd"])


def test_a_process_given_the_env_takes_exactly_the_recorded_simd_targets():
    """Each prefix of this machine's targets, as a record: a new process with its env uses those
    and no more, and the lowest one computes np.exp as a process with all higher ones off."""
    here = numeric_platform()
    if not here["numpy_simd"]:
        pytest.skip("numpy dispatches no SIMD target on this CPU")
    results = []
    for k in range(1, len(here["numpy_simd"]) + 1):
        rec = dict(here, numpy_simd=here["numpy_simd"][:k])
        got = _probe(reproduce_env(rec, here))
        assert got["numerics"]["numpy_simd"] == rec["numpy_simd"]
        assert mismatch(rec, got["numerics"]) is None
        results.append(got["exp"])
    full = _probe({})
    assert full["numerics"]["numpy_simd"] == here["numpy_simd"] and full["exp"] == results[-1]


def test_what_cannot_be_reproduced_is_named():
    here = numeric_platform()
    assert "numpy" in mismatch(dict(here, numpy="0.0.1"), here)
    assert "blas_version" in mismatch(dict(here, blas_version="9.9"), here)
    why = mismatch(dict(here, numpy_simd=[*here["numpy_simd"], "FUTURE_SIMD"]), here)
    assert "FUTURE_SIMD" in why and "not available here" in why
    env = reproduce_env(dict(here, blas_core="Sandybridge"), here)
    assert env.get("OPENBLAS_CORETYPE") == ("Sandybridge" if here.get("blas") == "openblas" else None)


def test_the_roundoff_floor_makes_plain_cvt_independent_of_the_transform():
    """The calibrated plain-CVT case, whose far UAVs sense only the solver's roundoff at first:
    with the default roundoff floor its results under the two exact-to-roundoff transforms
    (dense DCT matrices, scipy.fft) agree to 1e-9; reading roundoff as signal
    (roundoff_floor = 0) they differ by more than 1e-3, as between CPUs (README, *Numerics*)."""
    import ground_station.plume.solver as solver
    from ground_station.calibrate import CALIBRATED_DIR
    from ground_station.outputs import from_sim_result
    from ground_station.simulate import simulate
    from sprayswarm.config import load_mission

    def totals(floor: float | None, fft: bool) -> np.ndarray:
        mp = pytest.MonkeyPatch()
        if fft:
            mp.setattr(solver, "MATRIX_MAX_SIDE", 0)
        try:
            m = load_mission(CALIBRATED_DIR / "cvt.toml",
                             overrides=None if floor is None else [f"sensors.roundoff_floor={floor}"])
            s = from_sim_result(simulate(m)).summary
        finally:
            mp.undo()
        return np.array([s["P_final"], *s["spray_total"]])

    a, b = totals(None, False), totals(None, True)
    assert np.max(np.abs(a - b) / np.abs(a)) < 1e-9
    c, d = totals(0.0, False), totals(0.0, True)
    assert np.max(np.abs(c - d) / np.abs(c)) > 1e-3
