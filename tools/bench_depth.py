"""Throughput of the forest's depth camera: the analytic batch (``camera.render_depth``, numba,
one thread) against Drake's ``RgbdSensor`` with the VTK renderer (``drake_render``) and a
numpy ray caster, in one process, as images per second and their ratios.

Poses: ``--poses`` drone positions uniform in x in [-4, 4], y in [0, 14], z in [1, 3] m over
``--fields`` random fields (``ForestBatch.from_seeds(range(fields))``), level, yaw 0. The
analytic rate is the best of ``--repeats`` runs over all of them (after one compile run);
Drake renders the first ``--drake-poses`` of them one by one (its rate excludes building each
field's diagram, reported apart); numpy the first ``--numpy-poses`` (every pixel against every
cylinder, vectorised over pixels and cylinders, one image at a time). Also reported: the
largest |depth difference| [m] of the analytic images from Drake's and numpy's, and the pixels
more than 1 cm from Drake's (silhouette pixels included).

    .venv/bin/python tools/bench_depth.py
    .venv/bin/python tools/bench_depth.py --poses 100000 --drake-poses 500 --out out/depth.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from drake_funnels import cli


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports neither Drake nor numba)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument("--fields", type=int, default=4, help="random fields (seeds 0, 1, ...)")
    parser.add_argument("--poses", type=int, default=5000, help="analytic images per run")
    parser.add_argument("--drake-poses", type=int, default=100, help="images Drake renders")
    parser.add_argument("--numpy-poses", type=int, default=100, help="images numpy renders")
    parser.add_argument("--repeats", type=int, default=3, help="analytic runs (best is kept)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the poses")
    parser.add_argument("--out", type=Path, default=None, help="JSON file (default: print only)")
    return parser


def random_poses(count: int, fields: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(env (count,), positions (count, 3) [m]) (module docstring)."""
    rng = np.random.default_rng(seed)
    env = rng.integers(0, fields, count)
    positions = rng.uniform((-4.0, 0.0, 1.0), (4.0, 14.0, 3.0), (count, 3))
    return env, positions


def numpy_depth(batch, env, positions, config) -> np.ndarray:
    """(R, H, W) z-depth [m] cast in numpy: every pixel against every plane and cylinder."""
    from drake_funnels.scenarios.forest import camera  # after parsing: --help imports no numba

    d = camera.world_rays(config)
    h, forest = d[..., :2], batch.config
    hh = np.sum(h * h, -1)
    out = np.empty((len(env), config.height, config.width))
    for i, (e, o) in enumerate(zip(env, camera.camera_positions(positions, config), strict=True)):
        with np.errstate(divide="ignore"):
            planes = [
                (plane - o[axis]) / d[..., axis]
                for plane, axis in ((0.0, 2), (forest.ceiling_z, 2))
                + ((forest.wall_inner_x, 0), (-forest.wall_inner_x, 0))
            ]
        w = o[:2] - batch.centres[e]  # (M, 2)
        bb = np.einsum("hwk,mk->mhw", h, w)
        cc = np.sum(w * w, -1) - batch.radii[e] ** 2
        disc = bb * bb - hh * cc[:, None, None]
        root = np.sqrt(np.maximum(disc, 0.0))
        near = (-bb - root) / hh
        t = np.where(near > 0, near, (-bb + root) / hh)
        t = np.concatenate([np.stack(planes), np.where(disc >= 0, t, np.inf)])
        t[~(t > 0)] = np.inf
        out[i] = t.min(0)
    return out


def main(argv: list[str] | None = None) -> dict:
    """Runs the benchmark (module docstring); prints the report as one JSON line."""
    args = build_parser().parse_args(argv)
    for name in ("fields", "poses", "drake_poses", "numpy_poses", "repeats"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1")
    # Here, after parsing: --help imports no Drake or numba.
    from drake_funnels.scenarios.forest import camera, drake_render
    from drake_funnels.scenarios.forest.field import ForestBatch

    config = camera.CameraConfig()
    batch = ForestBatch.from_seeds(range(args.fields))
    env, positions = random_poses(args.poses, args.fields, args.seed)

    t0 = time.perf_counter()
    camera.render_depth(batch, env[:1], positions[:1], config)
    first_call = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        camera.render_depth(batch, env, positions, config)
        times.append(time.perf_counter() - t0)
    analytic_rate = args.poses / min(times)

    nd = min(args.drake_poses, args.poses)
    drake_env, drake_pos = env[:nd], positions[:nd]
    drake = np.empty((nd, config.height, config.width), dtype=np.float32)
    build = render = 0.0
    for e in np.unique(drake_env).tolist():
        at = np.flatnonzero(drake_env == e)
        t0 = time.perf_counter()
        renderer = drake_render.ForestRenderer(batch, e, config)
        t1 = time.perf_counter()
        for i in at:
            drake[i] = renderer.depth(drake_pos[i])
        build, render = build + t1 - t0, render + time.perf_counter() - t1
    analytic = camera.render_depth_metric(batch, drake_env, drake_pos, config)
    both = (analytic < config.max_depth) & np.isfinite(drake)
    with np.errstate(invalid="ignore"):
        diff = np.abs(analytic - drake)[both]

    nn = min(args.numpy_poses, args.poses)
    t0 = time.perf_counter()
    reference = numpy_depth(batch, env[:nn], positions[:nn], config)
    numpy_rate = nn / (time.perf_counter() - t0)
    ours = camera.render_depth_metric(batch, env[:nn], positions[:nn], config)
    hit = np.isfinite(reference)

    report = {
        "image": [config.width, config.height],
        "fields": args.fields,
        "analytic_images": args.poses,
        "analytic_images_per_s": round(analytic_rate, 1),
        "analytic_first_call_s": round(first_call, 3),
        "drake_images": nd,
        "drake_images_per_s": round(nd / render, 1),
        "drake_build_s_per_field": round(build / len(np.unique(drake_env)), 4),
        "numpy_images": nn,
        "numpy_images_per_s": round(numpy_rate, 1),
        "ratio_analytic_over_drake": round(analytic_rate * render / nd, 1),
        "ratio_analytic_over_numpy": round(analytic_rate / numpy_rate, 1),
        "max_abs_diff_vs_drake_m": float(diff.max()) if diff.size else None,
        "pixels_over_1cm_vs_drake": int(np.count_nonzero(diff > 0.01)),
        "hit_miss_disagreements_vs_drake": int(
            np.count_nonzero((analytic < config.max_depth) != np.isfinite(drake))
        ),
        "max_abs_diff_vs_numpy_m": float(np.abs(ours[hit] - reference[hit]).max()),
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
    }
    line = json.dumps(report)
    print(line)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(line + "\n")
    return report


if __name__ == "__main__":
    main()
