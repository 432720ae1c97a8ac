"""``rtctrl config``: the shipped configurations.

* ``rtctrl config list``: the shipped configurations (the names ``--config`` takes) with their
  first comment line, and the other shipped files (the zenoh JSON5 files, the user dictionary);
* ``rtctrl config show NAME``: print one, unchanged (``rtctrl config show default > mine.yaml``);
  NAME is a configuration name (``default``) or a shipped file name (``zenoh-acl.json5``);
* ``rtctrl config init DIR``: copy every shipped file into DIR for editing (made when missing);
  refuses, naming the file, when one exists, unless ``--force``. Nothing is copied when one is
  refused. A relative path in a copied configuration (``telemetry.zenoh_config: zenoh-acl.json5``)
  is relative to the configuration's own folder, so the copies find each other.

The shipped files are :data:`rtctrl.config.SHIPPED` (the repository's ``config/`` folder; package
data in an installed wheel).
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from rtctrl.config import SHIPPED, shipped_names
from rtctrl.errors import RtctrlError


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The actions ``list``, ``show NAME``, ``init DIR [--force]``."""
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    actions.add_parser("list", help="the shipped configurations and files")
    show = actions.add_parser("show", help="print a shipped configuration (or file), unchanged")
    show.add_argument("name", metavar="NAME", help="configuration name (default, hil-virtual, ...) or file name")
    init = actions.add_parser("init", help="copy the shipped configurations into DIR for editing")
    init.add_argument("folder", metavar="DIR", type=Path, help="destination folder (made when missing)")
    init.add_argument("--force", action="store_true", help="overwrite files that exist in DIR")


def shipped_files() -> list[Path]:
    """Every shipped file (configurations first, then the rest), sorted by name."""
    files = [p for p in SHIPPED.iterdir() if p.is_file() and not p.name.startswith(".")]
    return sorted(files, key=lambda p: (p.suffix != ".yaml", p.name))


def shipped_file(name: str) -> Path:
    """The shipped file ``name`` names: ``<name>.yaml`` for a configuration name, else the file itself."""
    if "/" not in name and name not in ("", ".", ".."):   # a name, never a way out of the folder
        for candidate in (SHIPPED / f"{name}.yaml", SHIPPED / name):
            if candidate.is_file():
                return candidate
    known = ", ".join(shipped_names() + [p.name for p in shipped_files() if p.suffix != ".yaml"])
    raise RtctrlError(f"no shipped configuration or file named {name!r} (shipped: {known})")


def _summary_line(path: Path) -> str:
    """The first comment line of a shipped file, without the ``# rtctrl:`` / ``//`` prefix."""
    for line in path.read_text(encoding="utf-8").splitlines():
        text = line.strip()
        if text.startswith(("#", "//")):
            text = text.lstrip("#/ ").removeprefix("rtctrl:").strip()
            if text:
                return text
    return ""


def run(args: argparse.Namespace, cfg: object) -> int:
    """Carry out the action; exit 0, or 1 with one line (an unknown name, a file that exists)."""
    if args.action == "list":
        print(f"shipped configurations (rtctrl run --config NAME), in {SHIPPED.resolve()}:")
        for path in shipped_files():
            label = path.stem if path.suffix == ".yaml" else path.name
            print(f"  {label:<28s}{_summary_line(path)}")
        return 0
    if args.action == "show":
        sys.stdout.write(shipped_file(args.name).read_text(encoding="utf-8"))
        return 0
    folder: Path = args.folder
    files = shipped_files()
    if not args.force:
        for src in files:
            dest = folder / src.name
            if dest.exists():
                raise RtctrlError(f"{dest} exists: not overwritten (--force replaces it; nothing was copied)")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        for src in files:
            shutil.copyfile(src, folder / src.name)
    except OSError as exc:
        raise RtctrlError(f"cannot copy the shipped configurations into {folder}: {exc}") from None
    print(f"rtctrl config init: {len(files)} files in {folder}: {', '.join(p.name for p in files)}")
    print(f"  run one with: rtctrl run --config {folder / 'default.yaml'}")
    return 0
