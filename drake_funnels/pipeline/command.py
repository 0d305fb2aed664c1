"""Runs the pipeline on a scenario: funnels -> prior -> bound -> evaluate -> report (paper
Sec. VI-A, Table I), each stage resuming from the files already in the output folder.

    drake-funnels pipeline --scenario highway --scale small --out out/demo
    drake-funnels pipeline --scenario highway --scale paper --out out/paper

The stages and their files: ``drake_funnels.pipeline.stages`` and ``.layout``. A stage whose
outputs exist is skipped unless ``--force`` names it (or ``all``); an interrupted prior stage
continues from its checkpoint. A stage whose input files neither exist nor come from an
earlier stage of ``--stages`` stops the run before it starts, naming the files and the stages
to run first. ``OUT/timings.json`` holds the seconds of every stage that ran and
``OUT/summary.json`` the table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from drake_funnels import cli
from drake_funnels.pipeline.layout import MissingInputError
from drake_funnels.pipeline.names import BACKENDS, SCALE_NAMES, SCENARIO_NAMES, STAGES, VARIANTS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The pipeline's options (standard library only: ``--help`` imports neither Drake nor
    torch)."""
    parser.add_argument(
        "--scenario",
        choices=SCENARIO_NAMES,
        default="highway",
        help="the task: 'highway' (the car in traffic, paper Sec. VI-A, Table I) or 'forest' "
        "(the drone through trees with a depth camera, Sec. VI-B, Table II)",
    )
    parser.add_argument(
        "--scale",
        choices=SCALE_NAMES,
        default="small",
        help="sizes of the run: 'tiny' (seconds per stage, for tests), 'small' (the highway: "
        "about 6 min on 2 cores, N = 500, m = 20; the forest: N = 300, m = 10), 'paper' "
        "(Tables I and II: N = 4000, m = 40)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("out/pipeline_small"),
        help="output folder; one scenario and scale per folder, its stages resume from the "
        "files there",
    )
    parser.add_argument(
        "--stages",
        nargs="+",
        choices=STAGES,
        default=list(STAGES),
        metavar="STAGE",
        help="stages to run, in the order funnels -> prior -> bound -> evaluate -> report; each "
        "reads the files of the one before",
    )
    parser.add_argument(
        "--variants",
        nargs="+",
        choices=VARIANTS,
        default=list(VARIANTS),
        metavar="VARIANT",
        help="'funnels' (the method) and 'nominal' (the ablation: zero-width funnels)",
    )
    parser.add_argument(
        "--force",
        nargs="*",
        choices=(*STAGES, "all"),
        default=[],
        metavar="STAGE",
        help="rerun these stages (or 'all') even if their outputs exist",
    )
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="process",
        help="where policies are evaluated: a process pool, this process, or ray",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes of the 'process' and 'ray' backends (default: the CPUs available)",
    )
    parser.add_argument(
        "--no-progress", action="store_true", help="no progress bars (the stage lines stay)"
    )
    parser.add_argument(
        "--es-from-scratch",
        action="store_true",
        help="ES from mu = 0, sigma = 2 without the expert's clone (settles on 'always keep')",
    )


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    """The pipeline's command line on its own (``drake-funnels pipeline``'s options)."""
    parser = cli.argument_parser(__doc__, prog=prog)
    add_arguments(parser)
    return parser


def run(args: argparse.Namespace) -> dict:
    """Runs the pipeline as ``args`` ask (``runner.run_pipeline``): ``{"status", "summary"}``.
    Raises ``MissingInputError`` before running anything if a stage's input is missing."""
    from drake_funnels.pipeline import runner  # after parsing: --help imports no Drake, torch

    return runner.run_pipeline(
        args.out,
        args.scenario,
        args.scale,
        stages=args.stages,
        variants=args.variants,
        force=args.force,
        backend=args.backend,
        workers=args.workers,
        progress=not args.no_progress,
        from_scratch=args.es_from_scratch,
    )


def main(argv: list[str] | None = None, prog: str | None = None) -> dict:
    """Runs the command line ``argv`` (default ``sys.argv[1:]``): :func:`run`'s result. A
    stage's missing input ends it with a one-line message (exit status 2)."""
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except MissingInputError as error:
        parser.exit(2, f"{parser.prog}: {error}\n")
