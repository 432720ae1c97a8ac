"""``rtctrl plot FILE``: time histories of a recording (errors, torques, lateness) as PNG."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rtctrl.config import Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="the MCAP recording")
    p.add_argument("--out", "-o", metavar="PNG", default=None, help="output image (default: FILE with .png)")
    p.add_argument("--dpi", type=int, default=110, help="image resolution (dots per inch)")


def run(args: argparse.Namespace, cfg: Config) -> int:
    from rtctrl.recording import plot_recording, read_recording

    out = Path(args.out) if args.out else Path(args.file).with_suffix(".png")
    path = plot_recording(read_recording(args.file), out, dpi=args.dpi)
    print(f"wrote {path}")
    return 0
