"""Command-line pieces shared by the drone's scripts (``tools/``, ``diagrams/``).

Kept out of the modules the funnel caches hash (``drone.py``, ``systems``, ``primitives``,
``funnels``): editing an argument's help text must not recompute a library.
"""

from __future__ import annotations

import argparse
import dataclasses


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
    """``drone.DroneParams()`` with the primitives' lateral end offsets replaced, if given."""
    from drake_funnels import drone

    params = drone.DroneParams()
    if lateral_offsets is None:
        return params
    primitives = dataclasses.replace(params.primitives, lateral_offsets=tuple(lateral_offsets))
    return dataclasses.replace(params, primitives=primitives)
