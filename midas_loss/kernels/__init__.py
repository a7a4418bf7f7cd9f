"""Compute back-ends (internal API).

- :mod:`.runtime`: the optional numba runtime (lazy import, backend choice, the row kernels'
  threads) and the decorators of the kernel modules; :mod:`.compile`: compiling them ahead of
  use.
- :mod:`.modes_numba`, :mod:`.cluster_numba`: compiled CPU kernels of Algorithm 1 and clustering.
- :mod:`.adl_numba`: the compiled CPU kernel of ADL's target (:func:`midas_loss.adl_target`).
- :mod:`.scan`, :mod:`.chunks`: running max/min scans, packed sort keys, and chunking (with
  every memory budget) of the vectorized torch code.
- :mod:`.render`: row-chunk rendering of Laplacian mixtures (and the CPU row-chunk threads).
- :mod:`.dme`, :mod:`.mixture_ce`: the dominant-modal estimator and the fused mixture CE.
"""
