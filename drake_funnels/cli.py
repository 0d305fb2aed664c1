"""Command-line pieces shared by the ``drake-funnels`` command (``drake_funnels.__main__``) and
the scripts under ``tools/`` and ``diagrams/``.

Standard library only at module level: a parser is built from these without importing Drake or
torch, so ``--help`` answers at once. Kept out of the modules the funnel caches hash
(``robots/``, ``systems``, ``primitives``, ``funnels``): editing an argument's help text must
not recompute a library.
"""

from __future__ import annotations

import argparse
import dataclasses

#: ``drone.FUNNEL_DISTURBANCE_FRACTION``: the drone scripts' default ``--fraction``, repeated
#: here for ``--help`` (``tests/test_cli.py`` checks that it agrees with ``robots/drone.py``).
DRONE_FUNNEL_DISTURBANCE_FRACTION = 0.8
#: ``drone.LIBRARY_STEP``: the drone funnels' time step [s] (checked as above).
DRONE_LIBRARY_STEP = 1.0 / 1024.0
#: ``drone.VERIFICATION_STEP``: the batched twin's step when verifying drone funnels [s].
DRONE_VERIFICATION_STEP = 1.0 / 1024.0

_COMMANDS = ("python ", ".venv/bin/python ", "drake-funnels ", ".venv/bin/drake-funnels ")


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the description's and epilog's line breaks and appends ``(default: X)`` to each
    option's help. Not to flags (their default is "off") nor to options whose default is None:
    their help says what they fall back to."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.nargs == 0:
            return action.help
        return super()._get_help_string(action)


def help_texts(doc: str) -> dict:
    """The ``ArgumentParser`` keywords that describe a command by its docstring ``doc``: its
    first paragraph as the description, its example command lines (the indented lines that
    start with ``python``, ``.venv/bin/python`` or ``drake-funnels``, with their ``\\``
    continuations) as the epilog, spaces collapsed, and :class:`HelpFormatter`."""
    examples, continued = [], False
    for line in doc.splitlines():
        if continued or (line.startswith(" ") and line.strip().startswith(_COMMANDS)):
            examples.append(("      " if continued else "  ") + " ".join(line.split()))
            continued = line.rstrip().endswith("\\")
    return {
        "description": doc.strip().split("\n\n")[0],
        "epilog": "examples:\n" + "\n".join(examples) if examples else None,
        "formatter_class": HelpFormatter,
    }


def argument_parser(doc: str, **kwargs) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` described by a script's docstring ``doc`` (:func:`help_texts`);
    ``kwargs`` go to ``ArgumentParser`` (e.g. ``prog``)."""
    return argparse.ArgumentParser(**help_texts(doc), **kwargs)


def add_lateral_offsets_argument(parser: argparse.ArgumentParser) -> None:
    """``--lateral-offsets M [M ...]``: the drone primitives' lateral end offsets [m]."""
    parser.add_argument(
        "--lateral-offsets",
        type=float,
        nargs="+",
        default=None,
        metavar="M",
        help="the primitives' lateral end offsets [m] (default: DronePrimitiveConfig's seven, "
        "-0.6 ... 0.6; drone.WHOLE_BOX_PRIMITIVES: -0.24 -0.16 -0.08 0 0.08 0.16 0.24)",
    )


def drone_params(lateral_offsets=None):
    """``drone.DroneParams()`` with the primitives' lateral end offsets [m] replaced, if given
    (imports Drake: call it after parsing the arguments)."""
    from drake_funnels.robots import drone  # here, not at the top: --help imports no Drake

    params = drone.DroneParams()
    if lateral_offsets is None:
        return params
    primitives = dataclasses.replace(params.primitives, lateral_offsets=tuple(lateral_offsets))
    return dataclasses.replace(params, primitives=primitives)


def add_meshcat_arguments(parser: argparse.ArgumentParser) -> None:
    """``--meshcat`` (draw into a live Meshcat server and print its URL) and
    ``--meshcat-seconds`` (how long to keep it up; default: until Enter)."""
    parser.add_argument(
        "--meshcat",
        action="store_true",
        help="also draw the scene in a live Meshcat server, print its URL and keep it up",
    )
    parser.add_argument(
        "--meshcat-seconds",
        type=float,
        default=None,
        help="with --meshcat: keep the server up this many seconds (default: until Enter)",
    )
