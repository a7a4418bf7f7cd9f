"""Command-line options shared by the target benchmark tables (private helper)."""

from __future__ import annotations

import argparse


def target_parser(doc: str, *, repeat: int) -> argparse.ArgumentParser:
    """Sizes, bins, members, modes per member, threads, repeats, and the hidden ``--child``."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["128x256", "256x512", "540x960"])
    ap.add_argument("--bins", type=int, default=192)
    ap.add_argument("--members", type=int, default=9)
    ap.add_argument("--max-modes", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=repeat)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    return ap
