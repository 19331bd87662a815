"""``orthopose`` command line: a thin argparse front over the modules.

Each subcommand lives in its own module that exposes ``add_parser(subparsers)``;
that function registers the subcommand and sets ``func`` (called with the parsed
namespace, returns an exit code).  Heavy imports (OpenCV, pyrender) belong inside
``func`` so that ``orthopose --help`` stays instant.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from . import __version__
from .errors import UserError

# Modules that contribute subcommands, in the order --help lists them.
COMMAND_MODULES = [
    "pipeline.demo",
    "pipeline.bench",
    "calib.cli",
    "render.cli",
    "pipeline.track",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="orthopose",
        description=(
            "Pose of a cooperative cubesat from the light emitters on its corners: "
            "tailored Kneip P3P + OLAE, synthetic rendering, camera calibration."
        ),
    )
    parser.add_argument("--version", action="version", version=f"orthopose {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"orthopose {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"orthopose {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:
        if os.environ.get("ORTHOPOSE_DEBUG"):
            raise
        print(f"orthopose {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
