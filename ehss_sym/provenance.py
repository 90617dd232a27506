"""What a generated result was computed with: library versions and the machine's arithmetic.

The commands that write ``results/`` record :func:`versions` in their JSON. The same inputs and seed
give the same bits on any number of workers and BLAS threads, but not on any CPU. OpenBLAS picks its
kernels by CPU at load time (``DYNAMIC_ARCH``), and glibc picks its ``exp``/``pow`` variants by the CPU's
features (FMA or not). Each of these rounds some results differently in the last bit, and a long search
(CMA-ES over thousands of simulations, hundreds of SQP steps) carries that bit into a different path.
Measured with ``python -m tuning.optimize --controller pd`` on one machine: ``OPENBLAS_CORETYPE=Sandybridge``
or ``GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2_Usable,-FMA_Usable,...`` each moved PD ``tuned``'s Kp from
47.646248 to 47.646496 / 47.646428; ``NPY_DISABLE_CPU_FEATURES`` did not move it. The ``machine`` entry
names these so a difference between two machines can be traced.
"""
from __future__ import annotations

import platform


def _cpu() -> str:
    """The CPU's model name and the widest x86 vector extension it reports (what OpenBLAS and glibc
    dispatch on), from Linux's ``/proc/cpuinfo``; else what ``platform`` knows."""
    model, flags = "", []
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and not model:
                    model = value.strip()
                elif key.strip() == "flags" and not flags:
                    flags = value.split()
    except OSError:
        pass
    simd = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), "")
    if simd and "fma" in flags:
        simd += " fma"
    return f"{model or platform.processor() or 'unknown CPU'} ({platform.machine()}{', ' + simd if simd else ''})"


def _blas() -> str:
    """numpy's BLAS and the kernels it chose on this CPU (``threadpoolctl``), e.g. 'openblas 0.3.31 Haswell'.

    scipy bundles an OpenBLAS of its own (0.3.30 beside numpy's 0.3.31 here), and which of the two
    ``threadpool_info`` lists first depends on which was loaded first; numpy's is named, by its path,
    so the entry is the same in every process (scipy's picks its kernels by the same CPU detection)."""
    import numpy  # noqa: F401  (loads the BLAS that threadpoolctl then reports)
    from threadpoolctl import threadpool_info

    libs = sorted((i for i in threadpool_info() if i.get("user_api") == "blas"),
                  key=lambda i: ("numpy" not in str(i.get("filepath", "")), str(i.get("filepath", ""))))
    if not libs:
        return "unknown BLAS"
    i = libs[0]
    return " ".join(str(x) for x in (i.get("internal_api"), i.get("version"), i.get("architecture")) if x)


def machine() -> str:
    """One line naming what decides the last bits here: CPU, vector extensions, BLAS kernels, C library."""
    libc = " ".join(x for x in platform.libc_ver() if x) or platform.system()
    return f"{_cpu()}; BLAS {_blas()}; {libc}"


def versions() -> dict[str, str]:
    """Python, CasADi, numpy and scipy versions and :func:`machine`, for a result's ``versions`` entry."""
    import casadi
    import numpy
    import scipy

    return {"python": platform.python_version(), "casadi": casadi.__version__, "numpy": numpy.__version__,
            "scipy": scipy.__version__, "machine": machine()}
