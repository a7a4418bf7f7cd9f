"""The machine line every benchmark table starts with (private helper).

A speed ratio depends on the CPU: the compiled kernels and torch's vectorized code run on
AVX-512 where the CPU has it and on AVX2 (half the width) where it does not, and the two
back-ends do not gain alike. So every table names the CPU model, its vector width, what numba
compiles for (an AVX-512 machine compiles for an AVX2 target with ``NUMBA_CPU_NAME=haswell
NUMBA_CPU_FEATURES=``; the name alone keeps the host's AVX-512 features, see
:func:`numba_target`), torch's CPU capability (``ATEN_CPU_CAPABILITY=avx2`` lowers torch's) and
the threads::

    machine: AMD EPYC, AVX-512; numba target znver4 (host) with the host's features (AVX-512);
    torch AVX512; 2 CPUs, 2 thread(s)

Run ``python benchmarks/_machine.py`` to print it alone.
"""

from __future__ import annotations

import os
import platform

__all__ = ["cpu_model", "machine_line", "numba_target", "torch_capability", "vector_width"]

#: LLVM CPU names -> their widest vector extension (those named in the docs, and their kin).
_AVX512_CPUS = ("skylake-avx512", "cascadelake", "cooperlake", "cannonlake", "icelake-client",
                "icelake-server", "tigerlake", "sapphirerapids", "graniterapids", "emeraldrapids",
                "znver4", "znver5", "x86-64-v4")
_AVX2_CPUS = ("haswell", "broadwell", "skylake", "alderlake", "raptorlake", "meteorlake",
              "znver1", "znver2", "znver3", "x86-64-v3")


def _cpuinfo(key: str) -> str | None:
    """The first ``key`` field of ``/proc/cpuinfo`` (Linux), or ``None``."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                name, sep, value = line.partition(":")
                if sep and name.strip() == key:
                    return value.strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; else what ``platform`` knows)."""
    return _cpuinfo("model name") or platform.processor() or platform.machine() or "unknown CPU"


def _width(features: set[str]) -> str:
    if "avx512f" in features:
        return "AVX-512"
    if "avx2" in features:
        return "AVX2"
    return "no AVX2" if features else "vector width unknown"


def vector_width() -> str:
    """``"AVX-512"``, ``"AVX2"`` or ``"no AVX2"`` from the CPU's flags (Linux; else unknown)."""
    flags = _cpuinfo("flags")
    return _width(set(flags.split()) if flags else set())


def _name_width(cpu: str) -> str:
    if cpu in _AVX512_CPUS:
        return "AVX-512"
    if cpu in _AVX2_CPUS:
        return "AVX2"
    if cpu in ("generic", "x86-64", "x86-64-v2"):
        return "no AVX2"
    return "width unknown"


def _with_features(width: str, features: str) -> str:
    """``width`` after LLVM feature switches such as ``-avx512f`` or ``+avx2``."""
    switch = {f[1:].strip(): f[0] == "+" for f in features.split(",") if f.strip()[:1] in "+-"}
    if switch.get("avx512f"):
        return "AVX-512"
    if switch.get("avx512f") is False and width == "AVX-512":
        width = "AVX2"
    if switch.get("avx2") is False:
        return "no AVX2"
    if switch.get("avx2") and width != "AVX-512":
        return "AVX2"
    return width


def numba_target() -> str:
    """What numba compiles for, read as numba reads ``NUMBA_CPU_NAME`` and
    ``NUMBA_CPU_FEATURES``, with that target's vector width.

    numba passes LLVM the host CPU's features unless ``NUMBA_CPU_FEATURES`` is set (``generic``
    aside), whatever ``NUMBA_CPU_NAME`` says: ``NUMBA_CPU_NAME=haswell`` alone still compiles
    AVX-512 code on an AVX-512 host. ``NUMBA_CPU_NAME=haswell NUMBA_CPU_FEATURES=`` (empty:
    the named CPU's own features) compiles for AVX2.
    """
    name = os.environ.get("NUMBA_CPU_NAME") or None
    features = os.environ.get("NUMBA_CPU_FEATURES")
    if features is None and name is not None and name.lower() == "generic":
        features = ""  # numba's own rule
    try:
        import llvmlite.binding as llvm
    except ImportError:
        return "none (numba is not installed)"
    cpu = name or llvm.get_host_cpu_name()
    where = "NUMBA_CPU_NAME" if name else "host"
    if features is None:
        return f"{cpu} ({where}) with the host's features ({vector_width()})"
    own = _name_width(cpu) if name else vector_width()
    if not features.strip():
        return f"{cpu} ({where}) with its own features ({own})"
    return f"{cpu} ({where}) with NUMBA_CPU_FEATURES={features} ({_with_features(own, features)})"


def torch_capability() -> str:
    """torch's CPU capability (``AVX512``, ``AVX2``, ``DEFAULT``; ``ATEN_CPU_CAPABILITY`` lowers it)."""
    try:
        import torch

        return str(torch.backends.cpu.get_cpu_capability())
    except (ImportError, AttributeError):
        return "unknown"


def machine_line(threads: int | str | None = None) -> str:
    """The line a table starts with: CPU model and vector width, numba's target, torch's
    capability, CPUs and (when given) the benchmark's threads."""
    line = (f"machine: {cpu_model()}, {vector_width()}; numba target {numba_target()}; "
            f"torch {torch_capability()}; {os.cpu_count()} CPUs")
    return line + (f", {threads} thread(s)" if threads is not None else "")


if __name__ == "__main__":
    print(machine_line())
