"""``python -m midas_loss.adapters apply|revert|status|check {psmnet,gwcnet,pcwnet} PATH``."""

from __future__ import annotations

import sys

from .patching import main

if __name__ == "__main__":
    sys.exit(main())
