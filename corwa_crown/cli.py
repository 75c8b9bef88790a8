"""The ``corwa`` command line.  Each sub-command lives in ``corwa_crown/commands``."""
from __future__ import annotations

import argparse
import sys
import warnings
from typing import List, Optional

from .commands import REGISTRY
from .systems.configio import ConfigError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="corwa",
        description="Certified multi-agent control: neural Co-RWA certificates proven with "
                    "CROWN bounds and input-domain branch-and-bound.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_text, add_args, _run) in REGISTRY.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_args(p)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    # torch 2.13 warns about torch.jit APIs that auto_LiRPA 0.3 uses internally; the
    # warning says nothing about the user's input, so keep it off the terminal.
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    _help, _add, run = REGISTRY[args.command]
    try:
        return int(run(args) or 0)
    except ConfigError as e:
        # the message already names the file and the field: a traceback adds nothing
        print(f"corwa {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
