"""What the speed benchmarks record of the machine: its processor, and the BLAS kernels the compiled rollout's
matrix products run.

The same benchmark has run at speeds more than 1.5x apart on this project's virtual machines, so each timing
records the processor it ran on. OpenBLAS picks a kernel for the processor when it loads, unless
``OPENBLAS_CORETYPE`` names one (some machine images force an older one, for old OpenBLAS builds that fail on
new processors; it slows a current one). The speed benchmarks record which kernels ran, so a page says what
its timings are of.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path


def loaded_blas_kernels() -> list[str]:
    """The kernel of each BLAS library loaded in this process (threadpoolctl's ``architecture``, e.g.
    ``SkylakeX``: AVX-512, ``Haswell``: AVX2), sorted, one entry per kernel. Call it once the forecasts have
    run (numba loads scipy's BLAS at the kernel's first call)."""
    from threadpoolctl import threadpool_info

    return sorted({str(lib.get("architecture")) for lib in threadpool_info() if lib["user_api"] == "blas"})


def processor() -> str:
    """The processor's model as Linux names it, with its family and model numbers (a virtual machine's name
    can be as vague as ``AMD EPYC``), e.g. ``AMD EPYC (family 26, model 2)``; where there is no
    ``/proc/cpuinfo``, what :mod:`platform` says."""
    cpuinfo = Path("/proc/cpuinfo")
    if not cpuinfo.exists():
        return platform.processor() or platform.machine()
    fields = {}
    for line in cpuinfo.read_text().splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())  # the first processor's
    name = fields.get("model name", platform.machine())
    if "cpu family" in fields and "model" in fields:
        return f"{name} (family {fields['cpu family']}, model {fields['model']})"
    return name


def record() -> dict:
    """What a speed benchmark's results record of the machine: ``processor`` (:func:`processor`),
    ``blas_kernels`` (:func:`loaded_blas_kernels`) and ``blas_kernel_forced``: ``OPENBLAS_CORETYPE`` where the
    environment sets it, else None (said on stdout too)."""
    forced = os.environ.get("OPENBLAS_CORETYPE")
    if forced:
        print(f"OPENBLAS_CORETYPE={forced} forces OpenBLAS's {forced} kernels: the timings are of those", flush=True)
    return {"processor": processor(), "blas_kernels": loaded_blas_kernels(), "blas_kernel_forced": forced}
