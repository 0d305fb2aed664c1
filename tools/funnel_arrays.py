"""Dumps the arrays of the robots' funnel libraries, and compares two dumps bit for bit.

    .venv/bin/python tools/funnel_arrays.py --out /tmp/arrays_a
    .venv/bin/python tools/funnel_arrays.py --out /tmp/arrays_b --libraries car_interval
    .venv/bin/python tools/funnel_arrays.py --compare /tmp/arrays_a /tmp/arrays_b

A dump recomputes each library without its cache (``cache_dir=False``; the drone's on two
processes) and writes ``<name>.npz``: every funnel's time grid, boxes, nominal, disturbance
bound, method arrays (``Funnel.arrays``: outlet zonotope, error sets, tubes) and inlet / outlet
set arrays, plus the library's common inlet. ``--compare`` checks that two dumps hold the same
arrays with the same bits (NaN equal to NaN) and exits 1 naming every array that differs and
by how much. A restructure of the funnel code should keep every array; a change of method
shows here what it moved.

The libraries: ``car_interval`` (``car.funnel_library()``), ``car_sos``
(``method="sos"``), ``drone_default`` (``drone.funnel_library()``, 80 % of the paper's box),
``drone_whole`` (``WHOLE_BOX_PRIMITIVES`` at the whole box). The drone's take about 3 min
each on two cores.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from drake_funnels import cli

LIBRARIES = ("car_interval", "car_sos", "drone_default", "drone_whole")


def build_parser():
    parser = cli.argument_parser(__doc__)
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("out/funnel_arrays"),
        help="folder the dump writes its .npz files to",
    )
    parser.add_argument(
        "--libraries",
        nargs="+",
        choices=LIBRARIES,
        default=list(LIBRARIES),
        help="which libraries to dump",
    )
    parser.add_argument(
        "--compare",
        type=Path,
        nargs=2,
        default=None,
        metavar=("FIRST", "SECOND"),
        help="compare two dumps bit for bit instead of dumping (default: dump)",
    )
    return parser


def compute(name: str):
    """The library ``name`` of :data:`LIBRARIES`, recomputed (no cache)."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.robots import car, drone

    if name == "car_interval":
        return car.funnel_library(cache_dir=False)
    if name == "car_sos":
        return car.funnel_library(method="sos", cache_dir=False)
    if name == "drone_default":
        return drone.funnel_library(cache_dir=False, workers=2)
    params = drone.DroneParams(primitives=drone.WHOLE_BOX_PRIMITIVES)
    return drone.funnel_library(
        params=params, disturbance=drone.DISTURBANCE_BOX, cache_dir=False, workers=2
    )


def _set_arrays(prefix: str, s) -> dict[str, np.ndarray]:
    return {f"{prefix}/{k}": v for k, v in vars(s).items() if isinstance(v, np.ndarray)}


def library_arrays(library) -> dict[str, np.ndarray]:
    """Every array of ``library`` by a path-like key (module docstring)."""
    arrays = {}
    for name, funnel in library.funnels.items():
        arrays |= {f"{name}/{k}": v for k, v in vars(funnel).items() if isinstance(v, np.ndarray)}
        arrays |= {f"{name}/arrays/{k}": np.asarray(v) for k, v in funnel.arrays.items()}
        arrays |= _set_arrays(f"{name}/inlet", funnel.inlet)
        arrays |= _set_arrays(f"{name}/outlet", funnel.outlet)
    return arrays | _set_arrays("inlet", library.inlet)


def differences(first: Path, second: Path) -> list[str]:
    """What differs between two dumps (empty: the same arrays, bit for bit)."""
    names = sorted({p.name for p in first.glob("*.npz")} | {p.name for p in second.glob("*.npz")})
    if not names:
        return [f"no .npz files in {first} or {second}"]
    found = []
    for name in names:
        if not (first / name).exists() or not (second / name).exists():
            found.append(f"{name}: in one dump only")
            continue
        with np.load(first / name) as a, np.load(second / name) as b:
            found += [f"{name}: {k} in one dump only" for k in sorted(set(a) ^ set(b))]
            for key in sorted(set(a) & set(b)):
                x, y = a[key], b[key]
                if x.shape != y.shape:
                    found.append(f"{name}: {key} shape {x.shape} vs {y.shape}")
                elif not np.array_equal(x, y, equal_nan=True):
                    gap = np.nanmax(np.abs(x.astype(float) - y.astype(float)))
                    found.append(f"{name}: {key} differs, by up to {gap:.3g}")
    return found


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.compare is not None:
        found = differences(*args.compare)
        print("\n".join(found) if found else "bitwise identical")
        return 1 if found else 0
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.libraries:
        started = time.perf_counter()
        arrays = library_arrays(compute(name))
        np.savez(args.out / f"{name}.npz", **arrays)
        print(f"{name}: {len(arrays)} arrays in {time.perf_counter() - started:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
