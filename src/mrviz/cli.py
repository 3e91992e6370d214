"""The ``mrviz`` command: discovers sub-commands in :mod:`mrviz.commands`."""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import pkgutil
import re
import sys

from mrviz.errors import InputError, JobFailed, Terminated, terminate_as_interrupt


class _Parser(argparse.ArgumentParser):
    """Option errors as one line (``mrviz CMD: error: ...``, with the closest
    valid choice when a value is misspelt) and exit status 2; an option the
    command does not have also gets the command's usage first
    (:meth:`unknown`)."""

    def unknown(self, extras: list[str]):
        """Arguments the command does not take: its usage, then the error."""
        self.exit(2, f"{self.format_usage()}{self.prog}: error: "
                     f"{unknown_arguments(self, extras)} (see {self.prog} --help)\n")

    def error(self, message: str):  # type: ignore[override]
        m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
        if m:
            choices = re.findall(r"'([^']*)'", m.group(2))
            close = difflib.get_close_matches(m.group(1), choices, n=1, cutoff=0.5)
            if close:
                message += f"; did you mean {close[0]!r}?"
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _options(parser: argparse.ArgumentParser) -> list[str]:
    return [o for a in parser._actions for o in a.option_strings if o.startswith("--")]


def unknown_arguments(parser: argparse.ArgumentParser, extras: list[str]) -> str:
    """The error for arguments the command does not take: each unknown option
    with the closest one it has (``--azimth``: did you mean ``--azimuth``?)."""
    parts = []
    known = _options(parser)
    for arg in extras:
        if not arg.startswith("-") or arg == "-":
            continue
        name = arg.split("=", 1)[0]
        close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
        parts.append(f"{name} (did you mean {close[0]}?)" if close else name)
    if parts:
        return (f"unknown option{'s' if len(parts) > 1 else ''} {', '.join(parts)}")
    return f"unexpected arguments: {' '.join(extras)}"


def build_parser() -> argparse.ArgumentParser:
    import mrviz.commands as commands

    parser = _Parser(
        prog="mrviz",
        description="Parallel visualization of out-of-core data as MapReduce jobs.",
    )
    # taken anywhere before a "--" (stripped before parsing); declared here for --help
    parser.add_argument("--no-server", action="store_true",
                        help="run the command in this process, not in the warm server "
                             "(also MRVIZ_SERVER=0; see mrviz server --help)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"mrviz.commands.{info.name}")
        module.register(sub)
    return parser


def _command_parser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices.get(name, parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (2 user error, 1 job failed, 130
    interrupted, 143 terminated). As the ``mrviz`` command (``argv`` None: the
    process's arguments) it runs in this user's warm server
    (:mod:`mrviz.server`) when it can; called with ``argv``, in this process."""
    if argv is not None:
        return run_in_process(list(argv))
    from mrviz.server import client

    argv = sys.argv[1:]
    code = client.run(argv)
    return run_in_process(argv) if code is None else code


def _without_no_server(argv: list[str]) -> list[str]:
    """``argv`` without ``--no-server`` (before a ``--``, which ends mrviz's own options)."""
    cut = argv.index("--") if "--" in argv else len(argv)
    return [a for a in argv[:cut] if a != "--no-server"] + argv[cut:]


def run_in_process(argv: list[str]) -> int:
    """Run the command ``argv`` in this process; returns its exit status."""
    parser = build_parser()
    argv = _without_no_server(argv)
    args, extras = parser.parse_known_args(argv)
    if extras:
        _command_parser(parser, args.command).unknown(extras)  # type: ignore[attr-defined]
    from mrviz.kernels.compile_notice import enabled

    try:
        # "compiling kernels" once on stderr when numba's cache is cold
        with enabled(), terminate_as_interrupt():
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
