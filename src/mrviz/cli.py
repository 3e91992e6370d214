"""The ``mrviz`` command: discovers sub-commands in :mod:`mrviz.commands`."""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

from mrviz.errors import InputError, JobFailed, Terminated, terminate_as_interrupt


class _Parser(argparse.ArgumentParser):
    """Option errors as one line (``mrviz CMD: error: ...``) and exit status 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    import mrviz.commands as commands

    parser = _Parser(
        prog="mrviz",
        description="Parallel visualization of out-of-core data as MapReduce jobs.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"mrviz.commands.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (2 user error, 1 job failed, 130
    interrupted, 143 terminated)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from mrviz.kernels.compile_notice import enable

    enable()  # "compiling kernels" once on stderr when numba's cache is cold
    try:
        with terminate_as_interrupt():
            return int(args.func(args) or 0)
    except Terminated:
        print("mrviz: terminated", file=sys.stderr)
        return 143
    except InputError as e:
        print(f"mrviz: error: {e}", file=sys.stderr)
        return 2
    except JobFailed as e:
        if e.detail and os.environ.get("MRVIZ_VERBOSE"):
            print(e.detail.rstrip(), file=sys.stderr)
        print(f"mrviz: job failed: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("mrviz: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
