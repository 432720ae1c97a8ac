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
    p.add_argument("--dpi", type=dpi_value, default=110, metavar="N",
                   help="image resolution, dots per inch (default 110)")


def dpi_value(text: str) -> int:
    """A ``--dpi`` value of the figure-writing commands: an integer 10..1200."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if not 10 <= value <= 1200:
        raise argparse.ArgumentTypeError(f"must be 10..1200, got {value}")
    return value


def run(args: argparse.Namespace, cfg: Config) -> int:
    from rtctrl.recording import plot_recording, read_recording

    out = Path(args.out) if args.out else Path(args.file).with_suffix(".png")
    path = plot_recording(read_recording(args.file), out, dpi=args.dpi)
    print(f"wrote {path}")
    return 0
