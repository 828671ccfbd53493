"""The ``ngvu`` command line: one sub-command per module in :mod:`ngvu_torch.commands`.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Bad input raises :class:`~ngvu_torch.errors.ConfigError`, printed here as one line (exit 2) before
anything is written.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import ConfigError

COMMANDS = ("run", "figures", "synapse", "cell", "arterial", "micro", "ensemble", "summarize", "surrogate", "sobol", "check",
            "data")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        one_line = " ".join(message.splitlines())
        sys.stderr.write(f"ngvu: error: {one_line}\n")
        raise SystemExit(2)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or of the command ``only`` alone (its module is the only one imported:
    ``figures`` imports matplotlib, ``run`` the coupled model, a second or more of start-up each)."""
    parser = _Parser(prog="ngvu", description="ngvu-torch: batched 3D-1D-0D NGVU model")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMANDS if only is None else (only,):
        try:
            mod = importlib.import_module(f"ngvu_torch.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"ngvu_torch.commands.{name}":
                continue  # command not built yet
            raise
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # a named command parses with its own module only; anything else (help, a typo) with every command's
    args = build_parser(argv[0] if argv and argv[0] in COMMANDS else None).parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except ConfigError as e:
        one_line = " ".join(str(e).splitlines())  # a value given on the command line may hold a newline
        sys.stderr.write(f"ngvu {args.command}: error: {one_line}\n")
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
