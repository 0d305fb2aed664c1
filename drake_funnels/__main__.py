"""The ``drake-funnels`` command (``python -m drake_funnels`` runs it too).

    drake-funnels pipeline --scenario highway --scale small --out out/demo
    drake-funnels pipeline --help

Commands: ``pipeline`` (``drake_funnels.pipeline.command``): funnels -> prior -> bound ->
evaluate on a scenario. Standard library only until a command runs: ``--help`` imports neither
Drake nor torch.
"""

from __future__ import annotations

import argparse
import sys

from drake_funnels import cli
from drake_funnels.pipeline import command as pipeline_command
from drake_funnels.pipeline.layout import MissingInputError


def build_parser() -> argparse.ArgumentParser:
    """``drake-funnels COMMAND [options]``."""
    parser = cli.argument_parser(__doc__, prog="drake-funnels")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    pipeline = commands.add_parser(
        "pipeline",
        help="funnels -> prior -> bound -> evaluate -> report on a scenario "
        "(drake-funnels pipeline -h)",
        **cli.help_texts(pipeline_command.__doc__),
    )
    pipeline_command.add_arguments(pipeline)
    pipeline.set_defaults(run=pipeline_command.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Runs the command line ``argv`` (default ``sys.argv[1:]``); returns the exit status. A
    pipeline stage's missing input ends it with a one-line message (exit status 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.run(args)
    except MissingInputError as error:
        parser.exit(2, f"{parser.prog} {args.command}: {error}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
