"""The ``corwa`` command line.  Each sub-command lives in ``corwa_crown/commands``."""
from __future__ import annotations

import argparse
import os
import sys
import warnings
from typing import List, Optional

from .commands import REGISTRY
from .systems.configio import ConfigError


def build_parser(only: Optional[str] = None) -> argparse.ArgumentParser:
    """The ``corwa`` parser.  only: the one command whose options are added (None: all).
    ``corwa --help`` lists every command from its name and help text alone, and a run
    of one command needs only that command's options: another command's options may
    import heavy modules (export's come from corwa_crown.benchmark, which loads torch),
    which must not delay ``corwa verify`` before its deadline is armed."""
    parser = argparse.ArgumentParser(
        prog="corwa",
        description="Certified multi-agent control: neural Co-RWA certificates proven with "
                    "CROWN bounds and input-domain branch-and-bound.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_text, add_args, _run) in REGISTRY.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or name == only:
            add_args(p)
    return parser


def _command_in(argv: List[str]) -> str:
    """The sub-command named by ``argv`` (its first non-option word; the top-level parser
    has no option that takes a value), or "" when there is none."""
    for a in argv:
        if not a.startswith("-"):
            return a
    return ""


def main(argv: Optional[List[str]] = None) -> int:
    # torch 2.13 warns about torch.jit APIs that auto_LiRPA 0.3 uses internally; the
    # warning says nothing about the user's input, so keep it off the terminal.
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(only=_command_in(argv))
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    _help, _add, run = REGISTRY[args.command]
    global _LAST_COMMAND
    _LAST_COMMAND = args.command
    try:
        return int(run(args) or 0)
    except ConfigError as e:
        # the message already names the file and the field: a traceback adds nothing
        print(f"corwa {args.command}: error: {e}", file=sys.stderr)
        return 2


_LAST_COMMAND: Optional[str] = None

# Commands whose outputs are all written and closed when they return (verify writes its
# result file atomically): the process may end at once.  Tearing down torch and a
# large traced bound graph takes about a second on a loaded machine, which would push
# `corwa verify --timeout T` past T + 2 s measured from outside.
_FAST_EXIT = {"verify"}


def entry() -> None:
    """Console-script entry point: ``main()``, then a fast exit for ``_FAST_EXIT`` commands."""
    rc = main()
    if _LAST_COMMAND in _FAST_EXIT:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(int(rc or 0))
    sys.exit(rc)


if __name__ == "__main__":
    entry()
