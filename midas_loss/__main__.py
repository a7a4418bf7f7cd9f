"""``python -m midas_loss ...`` (and ``torchrun ... -m midas_loss generate ...``)."""

from .cli import main

raise SystemExit(main())
