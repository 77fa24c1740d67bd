"""What the floating-point results of a run depend on, beyond the code and the config.

A lockstep run is repeatable bit for bit on one machine. Across machines it is repeatable only
where numpy and BLAS take the same code paths: numpy picks its SIMD kernels at import time by
what the CPU offers (on x86-64: ``X86_V3`` = AVX2, ``X86_V4`` = AVX-512, ...), and its AVX-512
``exp`` differs from the AVX2 one in the last bit for about 5 % of arguments; OpenBLAS picks
its kernels by CPU too. (Before the sensors' roundoff floor, plain-CVT missions amplified such
differences to a few per cent: README, *Paper fidelity*.) A record of results keeps
:func:`numeric_platform` beside them, and
:func:`reproduce_env` gives the environment that makes a more capable machine take the
recorded paths (``NPY_DISABLE_CPU_FEATURES``, ``OPENBLAS_CORETYPE``, both read when the
libraries load, so they apply to a new process only).
"""

from __future__ import annotations

import os
import platform

__all__ = ["numeric_platform", "numerics_line", "reproduce_env", "mismatch"]


def _numpy_simd() -> tuple[list[str], list[str]]:
    """numpy's dispatched SIMD targets in use in this process, and those its build has."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # numpy 1.x
        from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    built = list(__cpu_dispatch__)
    return [t for t in built if __cpu_features__.get(t)], built


def _blas() -> dict:
    """numpy's own BLAS (the one ``@`` and ``np.dot`` call; scipy may load another beside it)."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return {}
    import numpy as np

    libs = [lib for lib in threadpool_info() if lib.get("user_api") == "blas"]
    home = os.path.dirname(os.path.dirname(np.__file__))
    ours = [lib for lib in libs if os.path.basename(os.path.dirname(lib.get("filepath", ""))) == "numpy.libs"
            or lib.get("filepath", "").startswith(os.path.join(home, "numpy"))]
    lib = (ours or libs or [None])[0]
    if lib is None:
        return {}
    return {"blas": lib.get("internal_api"), "blas_version": lib.get("version"), "blas_core": lib.get("architecture")}


def numeric_platform() -> dict:
    """The machine, numpy's version and SIMD targets in use, and the BLAS with its kernel set:
    what two runs must share to agree bit for bit (plain data, for JSON)."""
    import numpy as np

    simd, built = _numpy_simd()
    return {"machine": platform.machine(), "numpy": np.__version__, "numpy_simd": simd,
            "numpy_simd_built": built, **_blas()}


def mismatch(record: dict, here: dict | None = None) -> str | None:
    """Why this process cannot take ``record``'s code paths, even with :func:`reproduce_env`
    (another numpy or BLAS build, or a SIMD target the record used that this CPU lacks); None
    if it can."""
    here = numeric_platform() if here is None else here
    for key in ("machine", "numpy", "blas", "blas_version"):
        if record.get(key) != here.get(key):
            return f"{key} is {here.get(key)!r} here, {record.get(key)!r} in the record"
    missing = [t for t in record.get("numpy_simd", []) if t not in here.get("numpy_simd", [])]
    if missing:
        return f"numpy's SIMD targets {missing} are in the record but not available here"
    return None


def reproduce_env(record: dict, here: dict | None = None) -> dict[str, str]:
    """Environment variables for a new process that takes ``record``'s numpy SIMD targets and
    BLAS kernels on this machine: every target the record did not use is switched off, and
    OpenBLAS is held to the record's kernel set. Empty when nothing needs switching."""
    here = numeric_platform() if here is None else here
    env = {}
    off = [t for t in here.get("numpy_simd", []) if t not in record.get("numpy_simd", [])]
    if off:
        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(off)
    core = record.get("blas_core")
    if record.get("blas") == "openblas" and core and core != here.get("blas_core"):
        env["OPENBLAS_CORETYPE"] = core
    return env


def numerics_line(record: dict) -> str:
    """One sentence for a report: the platform its numbers were made on."""
    blas = f"{record.get('blas')} {record.get('blas_version')} ({record.get('blas_core')} kernels)" if record.get("blas") else "an unknown BLAS"
    return (f"Numerics: {record.get('machine')}, numpy {record.get('numpy')} with SIMD targets "
            f"{', '.join(record.get('numpy_simd', [])) or 'none beyond the baseline'}, {blas}. Bit for bit only "
            f"where these are the same (README, *Paper fidelity*: `sprayswarm.numerics`).")
