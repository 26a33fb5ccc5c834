"""Command-line entry point ``modpkm-cnc``.

Each pipeline stage contributes its subcommands through an ``add_commands(subparsers)`` function in
its own ``commands`` module, so this file only dispatches. Every :class:`ModpkmError` ends the
program with its message on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import re
import signal
import sys
import threading

from modpkm_cnc.errors import ModpkmError

# Stages in pipeline order; a stage whose commands module does not exist yet is skipped.
_STAGES = (
    "modpkm_cnc.kinematics.commands",
    "modpkm_cnc.interpreter.commands",
    "modpkm_cnc.path.commands",
    "modpkm_cnc.planning.commands",
    "modpkm_cnc.output.commands",
    "modpkm_cnc.service.commands",
)


class _Parser(argparse.ArgumentParser):
    """argparse takes "-1e-3" (or "-inf") for an option, as it only knows "-1" and "-0.5" for negative
    numbers: "ik biglide3 -1e-3 0 0" and "--margin -1e-9" failed. Every float spelling is a number here
    (no option of ours looks like one); subcommand parsers are of this class too."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(
            r"^-(?:(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|inf|infinity|nan)$", re.IGNORECASE)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="modpkm-cnc",
        description="CNC postprocessor for modular parallel kinematic machines (Chablat & Wenger).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in _STAGES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.add_commands(sub)
    return parser


class Terminated(BaseException):
    """SIGTERM, raised where the process is so that every ``finally`` runs: the temporary output file is
    removed and the planner processes are stopped (the default action would leave both behind)."""


def _terminate(signum: int, frame: object) -> None:
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        return int(args.func(args) or 0)
    except ModpkmError as exc:
        print(f"modpkm-cnc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("modpkm-cnc: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("modpkm-cnc: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except BrokenPipeError:
        return 0
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
