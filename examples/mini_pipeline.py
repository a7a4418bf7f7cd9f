"""The MIDAS mini-reproduction on a CPU: ensemble -> `midas-loss generate` -> students -> Motorcycle.

    python examples/mini_pipeline.py            # every stage; 3 methods x 4 paired seeds, minutes
    python examples/mini_pipeline.py --full     # the larger run: 4 methods, 600 pairs, 400 steps
    python examples/mini_pipeline.py --quick    # a short run (running times: docs/mini_pipeline.md)
    python examples/mini_pipeline.py --study    # the paired study: 6 arms x 5 seeds, study.md
    python examples/mini_pipeline.py --help     # seeds, steps, workers, ...

The same as ``midas-loss demo``; the code is :mod:`midas_loss.toy.pipeline`. Needs the
``demo`` extra (scikit-image for the textures and the Motorcycle pair, Pillow, tqdm,
matplotlib for the figures).
"""

from __future__ import annotations

import sys

from midas_loss.cli.demo import main

if __name__ == "__main__":  # required: the workers are spawned processes
    sys.exit(main())
