"""Points of a funnel's inlet: the initial states a verification starts from
(``initial_states``), and the inlet's centre, extreme points and support function the
adversarial search aims with. Boxes, ellipsoids and parallelotopes, primitive-local frame."""

from __future__ import annotations

import numpy as np

from drake_funnels.checks import check_int
from drake_funnels.funnels.sets import Box, Ellipsoid, Parallelotope


def initial_states(
    inlet: Box | Ellipsoid,
    num_random: int,
    rng: np.random.Generator,
    max_corners: int | None = None,
):
    """Initial states (M, n): box corners, face centres, centre and random interior points; or,
    for an ellipsoid, its centre, its axis ends, and random boundary and interior points.
    ``max_corners`` caps the corners of a box or parallelotope at a random subset."""
    check_int("num_random", num_random, 0)
    if max_corners is not None:
        check_int("max_corners", max_corners, 0)
    if isinstance(inlet, Box):
        c, h = inlet.center, inlet.half_width
        n = inlet.dim
        faces = np.concatenate([c + np.diag(h), c - np.diag(h)])
        interior = c + rng.uniform(-1.0, 1.0, (num_random, n)) * h
        corners = _subset(inlet.corners(), max_corners, rng)
        pts = np.concatenate([corners, faces, c[None], interior])
        return np.clip(pts, inlet.lo, inlet.hi)  # c +- h may round past the faces
    if isinstance(inlet, Ellipsoid):
        n = inlet.dim
        # (x - c)' S (x - c) = rho  for  x = c + sqrt(rho) L^-T u, |u| = 1, S = L L'.
        chol = np.linalg.cholesky(inlet.S)
        to_x = np.sqrt(inlet.rho) * np.linalg.inv(chol).T
        u = rng.standard_normal((2 * num_random, n))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        u[num_random:] *= rng.random((num_random, 1)) ** (1.0 / n)
        axes = np.concatenate([np.eye(n), -np.eye(n)])
        pts = np.concatenate([np.zeros((1, n)), axes, u]) @ to_x.T
        return inlet.center + pts * (1.0 - 1e-12)
    if isinstance(inlet, Parallelotope):
        # Sample the box in the coordinates y = M x, map back, pull in by a relative 1e-9
        # towards the centre so that rounding of the inverse cannot place a point outside.
        n = inlet.dim
        c, h = 0.5 * (inlet.lo + inlet.hi), 0.5 * (inlet.hi - inlet.lo)
        grids = np.meshgrid(*[[-1.0, 1.0]] * n, indexing="ij")
        corners = _subset(np.stack([g.ravel() for g in grids], axis=-1), max_corners, rng)
        ys = np.concatenate(
            [
                corners,
                np.eye(n),
                -np.eye(n),
                np.zeros((1, n)),
                rng.uniform(-1.0, 1.0, (num_random, n)),
            ]
        )
        Minv = np.linalg.inv(inlet.M)
        centre = Minv @ c
        pts = (c + ys * h) @ Minv.T
        pts = centre + (pts - centre) * (1.0 - 1e-9)
        if not np.all(inlet.contains(pts)):
            raise RuntimeError("sampled initial states fell outside the parallelotope inlet")
        return pts
    raise TypeError(f"unsupported inlet type {type(inlet).__name__}")


def _subset(corners: np.ndarray, max_corners: int | None, rng: np.random.Generator):
    if max_corners is None or len(corners) <= max_corners:
        return corners
    return corners[np.sort(rng.choice(len(corners), size=max_corners, replace=False))]


def inlet_center(inlet: Box | Ellipsoid | Parallelotope) -> np.ndarray:
    """The inlet's centre (n,)."""
    if isinstance(inlet, Parallelotope):
        return np.linalg.solve(inlet.M, 0.5 * (inlet.lo + inlet.hi))
    return inlet.center.copy()


def inlet_extreme(inlet: Box | Ellipsoid, direction: np.ndarray) -> np.ndarray:
    """The inlet point maximising direction' x (rows of direction (M, n)) -> (M, n)."""
    direction = np.atleast_2d(direction)
    if isinstance(inlet, Box):
        return np.where(direction >= 0, inlet.hi, inlet.lo)
    if isinstance(inlet, Parallelotope):
        Minv = np.linalg.inv(inlet.M)
        coef = direction @ Minv
        y = np.where(coef >= 0, inlet.hi, inlet.lo)
        centre = inlet_center(inlet)
        return centre + (y @ Minv.T - centre) * (1.0 - 1e-9)
    s_inv = np.linalg.inv(inlet.S)
    v = direction @ s_inv
    norm = np.sqrt(np.maximum(np.einsum("mi,mi->m", v, direction), 1e-300))
    return inlet.center + np.sqrt(inlet.rho) * v / norm[:, None] * (1.0 - 1e-12)


def inlet_support(inlet: Box | Ellipsoid, direction: np.ndarray) -> np.ndarray:
    """max over the inlet of direction' (x - centre), rows of direction (..., n)."""
    if isinstance(inlet, Box):
        return np.abs(direction) @ inlet.half_width
    if isinstance(inlet, Parallelotope):
        coef = direction @ np.linalg.inv(inlet.M)
        return np.abs(coef) @ (0.5 * (inlet.hi - inlet.lo))
    s_inv = np.linalg.inv(inlet.S)
    return np.sqrt(inlet.rho * np.einsum("...i,ij,...j->...", direction, s_inv, direction))
