"""``rtctrl plot FILE``: time histories of a recording (errors, torques, lateness) as PNG."""
from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rtctrl.config import Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    from rtctrl.commands.options import dpi_value, output_file

    p.add_argument("file", metavar="FILE", help="the MCAP recording")
    p.add_argument("--out", "-o", metavar="PNG", type=output_file, default=None,
                   help="output image (default: FILE with .png)")
    p.add_argument("--dpi", type=dpi_value, default=110, metavar="N",
                   help="image resolution, dots per inch (default 110)")


def run(args: argparse.Namespace, cfg: Config) -> int:
    from rtctrl.commands.stats import read_recording_with_progress
    from rtctrl.errors import RecordingError
    from rtctrl.recording import plot_recording

    out = Path(args.out) if args.out else Path(args.file).with_suffix(".png")
    if out.exists() and Path(args.file).exists() and os.path.samefile(out, args.file):
        raise RecordingError(f"{out}: the image would replace the recording it is drawn from; give --out")
    path = plot_recording(read_recording_with_progress(args.file), out, dpi=args.dpi)
    print(f"wrote {path}")
    return 0
