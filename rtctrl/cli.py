"""The ``rtctrl`` command line.

Each subcommand lives in ``rtctrl/commands/<name>.py`` and provides
``add_arguments(parser)`` and ``run(args, cfg) -> int``, and may provide
``on_start()``, called first, before the arguments and the configuration are read
(the daemon installs its signal handlers there); modules are imported only when
their subcommand runs, so ``rtctrl --help`` stays fast and a subscriber machine
needs no solver.

Errors: a :class:`~rtctrl.errors.ConfigError` prints one line and exits 2,
any other :class:`~rtctrl.errors.RtctrlError` prints one line and exits 1;
neither shows a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from rtctrl import __version__
from rtctrl.errors import ConfigError, RtctrlError

#: name -> one-line help. The module is rtctrl.commands.<name>.
COMMANDS: dict[str, str] = {
    "run": "run the controller daemon on the configured drives",
    "simulate": "offline simulation of the configured controller on the nonlinear plant",
    "design": "compute (or load from cache) the H2 / H-inf / H_a designs",
    "compare": "run every controller on the same plant and disturbance; table and figures",
    "study": "kinds x disturbance models x paired seeds with confidence intervals, on Dask; cached",
    "monitor": "live terminal view of a running daemon over zenoh",
    "stats": "deadline statistics and tracking metrics of an MCAP recording",
    "plot": "draw the time histories of an MCAP recording as PNG",
    "recover": "turn a truncated MCAP recording into a valid file",
    "emulate": "run emulated CiA 402 drives and the plant in their own process on a python-can channel",
    "config": "list, print or copy the shipped configurations (config show NAME, config init DIR)",
}


def _parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(
        prog="rtctrl",
        description="Real-time MPC + anisotropic (H_a) control of a 4-drive planar parallel robot.",
    )
    parser.add_argument("--version", action="version", version=f"rtctrl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    subparsers = {}
    for name, help_text in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--config", "-c", metavar="PATH|NAME", default=None,
                       help="YAML configuration file, or the name of a shipped one (rtctrl config list); "
                            "default: the built-in defaults")
        p.add_argument("--set", dest="overrides", metavar="KEY.PATH=VALUE", action="append",
                       default=[], help="override one configuration key (repeatable)")
        p.set_defaults(_command=name)
        subparsers[name] = p
    return parser, subparsers


def _command_module(name: str):
    return importlib.import_module(f"rtctrl.commands.{name}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``rtctrl`` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, subparsers = _parser()
    # Subcommand arguments are added only for the chosen command (lazy imports).
    chosen = next((a for a in argv if a in COMMANDS), None)
    if chosen is not None:
        module = _command_module(chosen)
        getattr(module, "on_start", lambda: None)()
        module.add_arguments(subparsers[chosen])
    args = parser.parse_args(argv)
    module = _command_module(args._command)
    try:
        from rtctrl import config

        cfg = config.load(args.config, args.overrides)
        return int(module.run(args, cfg) or 0)
    except ConfigError as exc:
        print(f"rtctrl: config error: {exc}", file=sys.stderr)
        return 2
    except RtctrlError as exc:
        print(f"rtctrl: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("rtctrl: interrupted", file=sys.stderr)
        return 130
    finally:
        getattr(module, "on_exit", lambda: None)()


if __name__ == "__main__":
    sys.exit(main())
