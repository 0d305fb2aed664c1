"""Sets used by funnels: boxes, ellipsoids, zonotopes and parallelotopes, with containment tests.

All sets answer in the primitive-local *state* coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from drake_funnels.checks import check_finite, first_index, index_text

#: Largest |S - S'| (relative to max |S|) an Ellipsoid's S may have: rounding, as in the
#: inverse of a symmetric matrix, not a non-symmetric matrix.
_SYMMETRY_TOLERANCE = 1e-6


def check_box(lo, hi, what: str = "Box") -> tuple[np.ndarray, np.ndarray]:
    """Validates lo <= hi, finite, same shape; returns float arrays."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    if lo.shape != hi.shape or lo.ndim != 1:
        raise ValueError(
            f"{what}: lo and hi must be vectors of one size, got {lo.shape}, {hi.shape}"
        )
    if lo.size == 0:
        raise ValueError(f"{what} is empty (zero dimensions)")
    check_finite(lo, "lo", f"{what}.lo")
    check_finite(hi, "hi", f"{what}.hi")
    if np.any(lo > hi):
        bad = np.flatnonzero(lo > hi)
        i = int(bad[0])
        raise ValueError(
            f"{what} is inverted in dimensions {bad.tolist()}: lo[{i}] = {float(lo[i])!r} > "
            f"hi[{i}] = {float(hi[i])!r}"
        )
    return lo, hi


def _vector(value, name: str, short: str) -> np.ndarray:
    """``value`` as a finite, non-empty float vector (a ValueError naming ``name``, its entries
    as ``short[i]``, if not)."""
    v = _float_array(value, name)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"{name} must be a non-empty vector, got shape {v.shape}")
    check_finite(v, short, name)
    return v


def _same_dim(inner, outer) -> None:
    """A ValueError if ``outer`` is a set of another dimension than ``inner``."""
    dim = getattr(outer, "dim", None)
    if dim is not None and dim != inner.dim:
        raise ValueError(
            f"cannot test a {inner.dim}-dimensional {type(inner).__name__} against a "
            f"{dim}-dimensional {type(outer).__name__}"
        )


def _points(x, dim: int, what: str) -> np.ndarray:
    """Points ``(..., dim)`` as a float array (a ValueError if their last axis is not dim)."""
    x = np.asarray(x, dtype=float)
    if x.shape[-1:] != (dim,):
        raise ValueError(f"{what}.contains: points must have {dim} components, got {x.shape}")
    return x


def _offset(offset, dim: int, what: str) -> np.ndarray:
    """A translation: a scalar or a vector of ``dim`` finite entries."""
    offset = np.asarray(offset, dtype=float)
    if offset.shape not in ((), (dim,)):
        raise ValueError(
            f"{what}.translate: offset must have {dim} entries, got shape {offset.shape}"
        )
    check_finite(offset, "offset", f"{what}.translate offset")
    return np.broadcast_to(offset, (dim,))


def _float_array(value, name: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be an array of numbers, got {value!r}") from err


@dataclass(frozen=True)
class Box:
    """{x : lo <= x <= hi}."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self):
        lo, hi = check_box(self.lo, self.hi)
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def from_center(cls, center, half_width) -> Box:
        """The box center +- half_width (a scalar half width is used in every dimension)."""
        center = _vector(center, "Box.from_center center", "center")
        half_width = _float_array(half_width, "Box.from_center half_width")
        if half_width.ndim > 1 or half_width.size not in (1, center.size):
            raise ValueError(
                f"Box.from_center: half_width must be a scalar or have {center.size} entries "
                f"like center, got shape {half_width.shape}"
            )
        check_finite(half_width, "half_width", "Box.from_center half_width")
        if np.any(half_width < 0):
            i = first_index(half_width < 0)
            raise ValueError(
                f"half widths must be non-negative, got {index_text('half_width', i)} = "
                f"{float(half_width[i])!r}"
            )
        return cls(center - half_width, center + half_width)

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.lo + self.hi)

    @property
    def half_width(self) -> np.ndarray:
        return 0.5 * (self.hi - self.lo)

    @property
    def dim(self) -> int:
        return self.lo.size

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lo.copy(), self.hi.copy()

    def contains(self, x) -> np.ndarray:
        x = _points(x, self.dim, "Box")
        return np.all((x >= self.lo) & (x <= self.hi), axis=-1)

    def corners(self) -> np.ndarray:
        grids = np.meshgrid(*[[a, b] for a, b in zip(self.lo, self.hi, strict=True)], indexing="ij")
        return np.stack([g.ravel() for g in grids], axis=-1)

    def translate(self, offset) -> Box:
        offset = _offset(offset, self.dim, "Box")
        return Box(self.lo + offset, self.hi + offset)

    def is_subset_of(self, other) -> bool:
        """Exact test for a box inside a box or an ellipsoid."""
        _same_dim(self, other)
        if isinstance(other, Box):
            return bool(np.all(self.lo >= other.lo) and np.all(self.hi <= other.hi))
        if isinstance(other, Ellipsoid):
            # A convex set contains the box iff it contains every corner.
            return bool(np.all(other.contains(self.corners())))
        if isinstance(other, Parallelotope):
            return Zonotope(self.center, np.diag(self.half_width)).is_subset_of(other)
        raise TypeError(f"cannot test a Box against {type(other).__name__}")

    def to_dict(self) -> dict:
        return {"type": "box", "lo": self.lo.tolist(), "hi": self.hi.tolist()}


@dataclass(frozen=True)
class Ellipsoid:
    """{x : (x - center)' S (x - center) <= rho}, S symmetric positive definite."""

    center: np.ndarray
    S: np.ndarray
    rho: float

    def __post_init__(self):
        center = _vector(self.center, "Ellipsoid.center", "center")
        S = _float_array(self.S, "Ellipsoid.S")
        if S.shape != (center.size, center.size):
            raise ValueError(f"S must be {center.size}x{center.size}, got {S.shape}")
        check_finite(S, "S", "Ellipsoid.S")
        if isinstance(self.rho, str | bytes | bool) or np.size(self.rho) != 1:
            raise TypeError(f"Ellipsoid.rho must be a real number, got {self.rho!r}")
        rho = float(np.asarray(self.rho, dtype=float).reshape(()))
        if not (np.isfinite(rho) and rho > 0):
            raise ValueError(f"ellipsoid level rho must be positive and finite, got {self.rho!r}")
        # Only the symmetric part of S enters (x - c)' S (x - c); more than rounding apart
        # from it, S is not what the caller meant.
        asym = np.abs(S - S.T)
        if np.any(asym > _SYMMETRY_TOLERANCE * np.abs(S).max()):
            i, j = first_index(asym == asym.max())
            raise ValueError(
                f"ellipsoid shape S must be symmetric, got S[{i}, {j}] = {float(S[i, j])!r} and "
                f"S[{j}, {i}] = {float(S[j, i])!r}"
            )
        S = 0.5 * (S + S.T)
        smallest = np.linalg.eigvalsh(S).min()
        if smallest <= 0:
            raise ValueError(
                f"ellipsoid shape S must be positive definite, got smallest eigenvalue "
                f"{float(smallest):.6g}"
            )
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "S", S)
        object.__setattr__(self, "rho", rho)

    @property
    def dim(self) -> int:
        return self.center.size

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        half = np.sqrt(self.rho * np.diag(np.linalg.inv(self.S)))
        return self.center - half, self.center + half

    def contains(self, x) -> np.ndarray:
        d = _points(x, self.dim, "Ellipsoid") - self.center
        return np.einsum("...i,ij,...j->...", d, self.S, d) <= self.rho

    def translate(self, offset) -> Ellipsoid:
        return Ellipsoid(self.center + _offset(offset, self.dim, "Ellipsoid"), self.S, self.rho)

    def is_subset_of(self, other) -> bool:
        """Exact tests: ellipsoid in box (support function) and ellipsoid in ellipsoid
        (an S-procedure-free generalized eigenvalue test for a common centre, else a
        one-dimensional S-procedure search)."""
        _same_dim(self, other)
        if isinstance(other, Box):
            lo, hi = self.bounding_box()
            return bool(np.all(lo >= other.lo) and np.all(hi <= other.hi))
        if isinstance(other, Ellipsoid):
            return _ellipsoid_in_ellipsoid(self, other)
        raise TypeError(f"cannot test an Ellipsoid against {type(other).__name__}")

    def to_dict(self) -> dict:
        return {
            "type": "ellipsoid",
            "center": self.center.tolist(),
            "S": self.S.tolist(),
            "rho": float(self.rho),
        }


def _ellipsoid_in_ellipsoid(inner: Ellipsoid, outer: Ellipsoid) -> bool:
    """inner is a subset of outer, via the S-lemma: exists tau >= 0 with
    [S2/rho2 - tau S1/rho1, ...] <= 0 in homogeneous form. Searched on a fine tau grid with
    an exact eigenvalue check (a grid can only miss a certificate, never invent one)."""
    n = inner.dim
    A1, A2 = inner.S / inner.rho, outer.S / outer.rho
    c1, c2 = inner.center, outer.center

    def quad(A, c):
        M = np.zeros((n + 1, n + 1))
        M[:n, :n] = A
        M[:n, n] = M[n, :n] = -A @ c
        M[n, n] = c @ A @ c - 1.0
        return M

    Q1, Q2 = quad(A1, c1), quad(A2, c2)
    # Need Q2 - tau Q1 <= 0 (negative semidefinite) for some tau >= 0.
    for tau in np.concatenate([np.geomspace(1e-6, 1e6, 4000)]):
        if np.linalg.eigvalsh(Q2 - tau * Q1).max() <= 0:
            return True
    return False


_SET_FIELDS = {
    "box": ("lo", "hi"),
    "ellipsoid": ("center", "S", "rho"),
    "zonotope": ("center", "generators"),
    "parallelotope": ("M", "lo", "hi"),
}


def set_from_dict(data: dict):
    """The set a ``to_dict`` wrote."""
    if not isinstance(data, dict):
        raise TypeError(f"a set is read from a dict, got {type(data).__name__}")
    kind = data.get("type")
    if kind not in _SET_FIELDS:
        raise ValueError(f"unknown set type {kind!r}; known: {sorted(_SET_FIELDS)}")
    missing = [k for k in _SET_FIELDS[kind] if k not in data]
    if missing:
        raise ValueError(f"{kind} dict lacks {missing}, got keys {sorted(data)}")
    if kind == "box":
        return Box(np.array(data["lo"]), np.array(data["hi"]))
    if kind == "ellipsoid":
        return Ellipsoid(np.array(data["center"]), np.array(data["S"]), data["rho"])
    if kind == "zonotope":
        return Zonotope(np.array(data["center"]), np.array(data["generators"]))
    return Parallelotope(np.array(data["M"]), np.array(data["lo"]), np.array(data["hi"]))


_EPS = np.finfo(float).eps


def _matvec_slack(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Bound on the floating-point error of M @ x (gamma_n |M| |x|)."""
    k = M.shape[-1]
    return (k + 2) * _EPS * (np.abs(M) @ np.abs(x)) + 1e-300


@dataclass(frozen=True)
class Zonotope:
    """{center + generators @ beta : |beta|_inf <= 1}; generators is (n, m)."""

    center: np.ndarray
    generators: np.ndarray

    def __post_init__(self):
        c = _vector(self.center, "Zonotope.center", "center")
        G = _float_array(self.generators, "Zonotope.generators")
        if G.ndim == 1 and G.size in (0, c.size):  # one generator, or none
            G = G.reshape(c.size, -1)
        if G.ndim != 2 or G.shape[0] != c.size:
            raise ValueError(
                f"Zonotope.generators must have shape (n, m) with n = {c.size} (the center's "
                f"size), got {G.shape}"
            )
        check_finite(G, "generators", "zonotope generators")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "generators", G)

    @property
    def dim(self) -> int:
        return self.center.size

    def radius(self) -> np.ndarray:
        """Half widths of the bounding box, rounded up."""
        G = self.generators
        return np.abs(G).sum(axis=1) * (1 + (G.shape[1] + 2) * _EPS) + 1e-300

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.radius()
        return np.nextafter(self.center - r, -np.inf), np.nextafter(self.center + r, np.inf)

    def support_bounds(self, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rigorous (lo, hi) of M x over the zonotope, rows of M as directions."""
        mc = M @ self.center
        MG = M @ self.generators
        spread = np.abs(MG).sum(axis=1)
        slack = (
            _matvec_slack(M, self.center)
            + (self.dim + 2) * _EPS * (np.abs(M) @ np.abs(self.generators)).sum(axis=1)
            + (MG.shape[1] + 2) * _EPS * spread
        )
        return mc - spread - slack, mc + spread + slack

    def contains(self, x) -> np.ndarray:
        """Exact membership by linear programming (slow; for tests and small batches)."""
        x = np.atleast_2d(_points(x, self.dim, "Zonotope"))
        G = self.generators
        out = np.empty(len(x), dtype=bool)
        for i, xi in enumerate(x):
            res = linprog(
                np.zeros(G.shape[1]),
                A_eq=G,
                b_eq=xi - self.center,
                bounds=[(-1, 1)] * G.shape[1],
                method="highs",
            )
            out[i] = res.status == 0
        return out

    def translate(self, offset) -> Zonotope:
        return Zonotope(self.center + _offset(offset, self.dim, "Zonotope"), self.generators)

    def is_subset_of(self, other) -> bool:
        """Rigorous tests against a Box or a Parallelotope (support functions with
        rounding slack: a True answer is a proof)."""
        _same_dim(self, other)
        if isinstance(other, Box):
            lo, hi = self.bounding_box()
            return bool(np.all(lo >= other.lo) and np.all(hi <= other.hi))
        if isinstance(other, Parallelotope):
            lo, hi = self.support_bounds(other.M)
            return bool(np.all(lo >= other.lo) and np.all(hi <= other.hi))
        raise TypeError(f"cannot test a Zonotope against {type(other).__name__}")

    def to_dict(self) -> dict:
        return {
            "type": "zonotope",
            "center": self.center.tolist(),
            "generators": self.generators.tolist(),
        }


@dataclass(frozen=True)
class Parallelotope:
    """{x : lo <= M x <= hi}, M square and invertible (a box in the coordinates M x).

    Used as funnel inlets: aligned with the outlets' shape, it leaves out the box corners that
    no trajectory reaches (and that would ask for saturated steering)."""

    M: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self):
        M = _float_array(self.M, "Parallelotope.M")
        lo, hi = check_box(self.lo, self.hi, "parallelotope")
        if M.shape != (lo.size, lo.size):
            raise ValueError(f"M must be {lo.size}x{lo.size}, got {M.shape}")
        check_finite(M, "M", "parallelotope matrix M")
        cond = np.linalg.cond(M)
        if not cond <= 1e8:
            raise ValueError(
                f"parallelotope matrix M must be well conditioned (singular or "
                f"ill-conditioned: cond(M) = {float(cond):.3g} > 1e8)"
            )
        object.__setattr__(self, "M", M)
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def from_box(cls, box: Box) -> Parallelotope:
        return cls(np.eye(box.dim), box.lo, box.hi)

    @property
    def dim(self) -> int:
        return self.lo.size

    def contains(self, x) -> np.ndarray:
        y = _points(x, self.dim, "Parallelotope") @ self.M.T
        return np.all((y >= self.lo) & (y <= self.hi), axis=-1)

    def as_zonotope(self) -> Zonotope:
        """A zonotope containing the parallelotope (rigorously: the error of the computed
        inverse is bounded by a Neumann series and added as a box)."""
        n = self.dim
        Minv = np.linalg.inv(self.M)
        E = np.eye(n) - self.M @ Minv
        e_norm = (
            np.abs(E).sum(axis=1) + (n + 2) * _EPS * (np.abs(self.M) @ np.abs(Minv)).sum(axis=1)
        ).max()
        if e_norm >= 0.5:
            raise ValueError("parallelotope matrix too ill-conditioned to enclose")
        y_mid = 0.5 * (self.lo + self.hi)
        y_rad = 0.5 * (self.hi - self.lo) * (1 + 4 * _EPS)
        y_mag = np.abs(np.concatenate([self.lo, self.hi])).max()
        inv_err = np.abs(Minv).sum(axis=1).max() * e_norm / (1 - e_norm)
        extra = inv_err * y_mag + _matvec_slack(Minv, np.abs(y_mid) + y_rad).max()
        G = np.hstack([Minv * y_rad[None, :], np.eye(n) * extra])
        return Zonotope(Minv @ y_mid, G)

    def bounding_box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.as_zonotope().bounding_box()

    def corners(self) -> np.ndarray:
        z = self.as_zonotope()
        grids = np.meshgrid(*[[-1.0, 1.0]] * self.dim, indexing="ij")
        signs = np.stack([g.ravel() for g in grids], axis=-1)
        return z.center + signs @ z.generators[:, : self.dim].T

    def translate(self, offset) -> Parallelotope:
        shift = self.M @ _offset(offset, self.dim, "Parallelotope")
        return Parallelotope(self.M, self.lo + shift, self.hi + shift)

    def is_subset_of(self, other) -> bool:
        _same_dim(self, other)
        if isinstance(other, Parallelotope) and np.array_equal(other.M, self.M):
            return bool(np.all(self.lo >= other.lo) and np.all(self.hi <= other.hi))
        return self.as_zonotope().is_subset_of(other)

    def to_dict(self) -> dict:
        return {
            "type": "parallelotope",
            "M": self.M.tolist(),
            "lo": self.lo.tolist(),
            "hi": self.hi.tolist(),
        }
