"""Compute back-ends (internal API).

- :mod:`.runtime`: the optional numba runtime (lazy import, threading layer, lock, backend choice).
- :mod:`.jit`: numba decorators for kernel modules (importing it imports numba).
- :mod:`.modes_numba`, :mod:`.cluster_numba`: compiled CPU kernels of Algorithm 1 and clustering.
- :mod:`.scan`, :mod:`.chunks`: running max/min scans, packed sort keys and chunking of the
  vectorized torch code.
- :mod:`.dme`, :mod:`.mixture_ce`: the dominant-modal estimator and the fused mixture CE.
"""
