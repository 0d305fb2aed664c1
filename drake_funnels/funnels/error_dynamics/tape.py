"""The interval tape: forward-mode interval differentiation of a closed loop's expression graph.

:class:`IntervalTape` holds a closed loop's error dynamics ``e' = F(e, w, rho)`` as a
straight-line program over its SymPy DAG (``tape_graph``) and bounds F, its Jacobian and its
Hessian over boxes (``tape_duals``) and its linearisation remainder over error sets by Taylor
models (``tape_taylor``); :meth:`IntervalTape.error_dynamics` packages these as the interval
method's ``ErrorDynamics``.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import sympy

from drake_funnels.funnels.arithmetic.interval_arithmetic import (
    LAMBDIFY_MODULE,
    Interval,
    interval_matvec,
    unchecked_interval,
)
from drake_funnels.funnels.arithmetic.taylor_model import inverse_enclosure
from drake_funnels.funnels.error_dynamics import tape_duals, tape_graph, tape_taylor
from drake_funnels.funnels.error_dynamics.base import ErrorDynamics
from drake_funnels.funnels.error_dynamics.dual import point_combination, stack_bounds, triangle
from drake_funnels.funnels.error_dynamics.tape_taylor_program import taylor_program
from drake_funnels.funnels.validation import nominal_expressions


class IntervalTape:
    """The closed loop's error dynamics ``e' = F(e, w, rho)`` as a straight-line program over
    the SymPy DAG (shared subexpressions evaluated once), evaluated with forward-mode
    automatic differentiation (first and second order) in interval arithmetic.

    ``prepare_error_dynamics`` (``error_dynamics/symbolic.py``) differentiates the SymPy expression
    trees themselves, which for deep closed loops does not finish (the quadrotor's rpy'' is
    ~1e5 operations as a tree, ~400 as a DAG); this evaluates the same expressions in
    milliseconds.

    The tube bounds (values, gradients, Hessians over a tube, :meth:`tube_derivatives`) run as
    one compiled program by default (``compiled_duals``, ``funnels/arithmetic/dual_kernel.py``:
    the arithmetic of :meth:`evaluate_nodes` and ``dual.tighten``, only the gradient and
    Hessian entries that are not identically zero computed); :meth:`evaluate_nodes` stays the
    reference the tests compare it with.

    Coordinates: the tape's inputs and outputs are ``y = P e`` for an invertible ``P``
    (:meth:`set_transform`; ``P^-1`` enclosed rigorously), so that ``funnels.interval`` works
    on well-scaled boxes. Rigour: every operation is an interval operation rounded outward
    (``dual.fmul``, ``dual.fadd``, the ``interval_arithmetic`` functions for sqrt, sin, cos,
    atan2); the value, gradient and Hessian of every node enclose the true ranges over the
    input box, and ``dual.tighten`` intersects each with its mean-value form about ``e = w =
    0``, which keeps that property (``mean_value_nodes``; on the drone about 3x narrower
    Jacobians in the angular rows).
    """

    def __init__(self, dynamics, nominal_map, transform=None):
        """``dynamics``: a ``ClosedLoopDynamics`` (states x, disturbances w, reference r);
        ``nominal_map(r)``: the nominal state of a reference (SymPy in, SymPy or floats out);
        ``transform``: the initial ``P`` (default identity)."""
        symbols, exprs = dynamics.sympy_form()
        n, d, k = dynamics.num_states, dynamics.num_disturbances, dynamics.num_reference
        self.n, self.d, self.k = n, d, k
        xs, ws, rs = symbols[:n], symbols[n : n + d], symbols[n + d :]
        es = sympy.symbols(f"e0:{n}")
        #: x_nom(r), the nominal state of a reference (SymPy in, SymPy or floats out).
        self.nominal_map = nominal_map
        xnom = nominal_expressions(nominal_map, rs, n)
        self._nominal = sympy.lambdify(list(rs), xnom, modules=[LAMBDIFY_MODULE], cse=True)
        self._cache: dict = {}
        self._taylor_program: dict | None = None
        self.set_transform(np.eye(n) if transform is None else transform)
        #: Tighten every node by its mean-value form about e = w = 0 (see ``dual.tighten``).
        self.mean_value_nodes = True
        #: Also bound the linearisation remainder by second-order Taylor models in the error
        #: set's shape coordinates (:meth:`remainder_model`).
        self.taylor_remainder = True
        #: Run the remainder's Taylor-model additions and products one step at a time as one
        #: compiled program (``funnels/arithmetic/taylor_kernel.py``; False: ``TaylorModel``'s
        #: numpy code, the same arithmetic, about 30x slower on the drone).
        self.compiled_remainder = True
        #: Evaluate the tube bounds' values, gradients and Hessians as one compiled program
        #: (``funnels/arithmetic/dual_kernel.py``; False: :meth:`evaluate_nodes`' numpy code,
        #: the same arithmetic).
        self.compiled_duals = True
        #: The operations in topological order (``tape_graph``) and the outputs' indices.
        self.ops, self.outputs = tape_graph.error_graph(exprs, xs, xnom, es, ws, rs)
        #: Per node: whether it depends on e or w (else on the reference only).
        self.depends_on_error = tape_graph.depends_on_error(self.ops)
        #: The ``ErrorDynamics`` made of this tape (:meth:`error_dynamics`; set by
        #: ``funnels.interval.interval_error_dynamics``),
        #: kept here by it for reuse; None until then.
        self.ed: ErrorDynamics | None = None

    # -- the linear change of coordinates y = P e ------------------------------------------
    def set_transform(self, P) -> None:
        """Use the coordinates ``y = P e`` (P: (n, n) floats, invertible). ``P^-1`` is enclosed
        rigorously: ``X = inv(P)`` in floating point, ``R = I - P X`` bounded with rounding,
        and ``|P^-1 - X| <= ||X|| r / (1 - r)`` entrywise for ``r = ||R||_inf < 1``."""
        P = np.array(P, dtype=float)
        n = self.n
        if P.shape != (n, n) or not np.all(np.isfinite(P)):
            raise ValueError(f"transform must be a finite ({n}, {n}) matrix, got shape {P.shape}")
        X, delta = inverse_enclosure(P, "transform")
        self.P, self.X = P, X
        self.Q = unchecked_interval(
            np.nextafter(X - delta, -np.inf), np.nextafter(X + delta, np.inf)
        )
        self.Q_delta = float(delta)
        self._cache = {}

    def nominal_state_interval(self, *r) -> list:
        """x_nom(r) (state coordinates) over intervals r."""
        return [Interval.lift(v) for v in self._nominal(*r)]

    def nominal_interval(self, *r) -> list:
        """x_nom(r) in tape coordinates over intervals r."""
        return self.to_y(self.nominal_state_interval(*r))

    def to_y(self, xs: list) -> list:
        """``P x`` for a list of n Intervals (each scalar or (K,)), rounded outward."""
        lo, hi = point_combination(self.P, stack_bounds(xs, lo=True), stack_bounds(xs, lo=False))
        return [unchecked_interval(lo[i], hi[i]) for i in range(self.n)]

    def to_e(self, ys: list) -> list:
        """``P^-1 y`` for a list of n Intervals, with the enclosure Q of ``P^-1``."""
        ys = [Interval.lift(y) for y in ys]
        out = []
        for i in range(self.n):
            acc = None
            for j in range(self.n):
                q = unchecked_interval(self.Q.lo[i, j], self.Q.hi[i, j])
                if self.Q.lo[i, j] == 0.0 and self.Q.hi[i, j] == 0.0:
                    continue
                term = q * ys[j]
                acc = term if acc is None else acc + term
            out.append(acc if acc is not None else Interval(np.zeros_like(ys[0].lo)))
        return out

    # -- duals over boxes --------------------------------------------------------------------
    def evaluate(self, e_cols, w_cols, r_cols, second: bool, centre=None) -> list:
        """Output duals (n) for e, w, r given as lists of Intervals or numbers, each scalar or
        of shape (K,). With ``centre`` (every node's dual at e = w = 0 from
        :meth:`evaluate_nodes`), each node is tightened by its mean-value form
        (``dual.tighten``)."""
        lift = self.evaluate_nodes(e_cols, w_cols, r_cols, second, centre)
        return [lift[o] for o in self.outputs]

    def evaluate_nodes(
        self, e_cols, w_cols, r_cols, second: bool, centre=None, reference_only: bool = False
    ) -> list:
        """Every node's dual (see :meth:`evaluate`); with ``reference_only``, only those of
        the nodes that do not depend on e or w (None for the others)."""
        return tape_duals.evaluate_nodes(
            self, e_cols, w_cols, r_cols, second, centre, reference_only
        )

    @cached_property
    def dual_program(self) -> dict:
        """The error-dependent nodes as a ``dual_kernel`` program (``tape_duals.dual_program``;
        independent of ``P``)."""
        return tape_duals.dual_program(self)

    def clear_cache(self) -> None:
        """Forgets the last :meth:`tube_derivatives` (whose arguments are matched by id)."""
        self._cache = {}

    def tube_derivatives(self, args, second: bool):
        """``(args, (J_lo, J_hi), (H_lo, H_hi) or None)``: the Jacobian (n, n + d, K) and, with
        ``second``, the Hessian (n, n + d, n + d, K) of F in tape coordinates over the boxes
        ``args`` (e, w, r: Intervals or numbers). The last result is kept and returned again
        for the same argument objects (funnels.interval asks for the Hessian next with the
        same arguments)."""
        key = tuple(id(a) for a in args)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is not None and (hit[2] is not None or not second):
            return hit
        n, d, k = self.n, self.d, self.k
        e, w, r = list(args[:n]), list(args[n : n + d]), list(args[n + d : n + d + k])
        (g_lo, g_hi), h_tri = tape_duals.output_derivatives(self, e, w, r, second)
        # y' = P e': the Jacobian and Hessian in y are P times those of e' in y (exact
        # linear combinations, rounded outward).
        J_lo, J_hi = point_combination(self.P, g_lo, g_hi)
        H_lo = H_hi = None
        if second:
            full = triangle(n + d)[2]
            H_lo, H_hi = point_combination(self.P, h_tri[0][:, full], h_tri[1][:, full])
        hit = (args, (J_lo, J_hi), (H_lo, H_hi) if second else None)
        self._cache = {key: hit}  # keeps args alive, so their ids stay unique
        return hit

    # -- the ErrorDynamics callables ---------------------------------------------------------
    def jac_ew_interval(self, *args, second: bool = True):
        """The Jacobian of F in (y, w) over the boxes ``args``: nested lists (n, n + d) of
        Intervals (K,)."""
        # Over a tube, funnels.interval asks for the Hessian next with the same arguments.
        J_lo, J_hi = self.tube_derivatives(args, second)[1]
        return [
            [unchecked_interval(J_lo[i, j], J_hi[i, j]) for j in range(J_lo.shape[1])]
            for i in range(self.n)
        ]

    def hessian_bounds(self, *args) -> tuple[np.ndarray, np.ndarray]:
        """``(H_lo, H_hi)``, each (n, n + d, n + d, K): the interval Hessian of F over the
        box ``args`` (as :meth:`hessian_interval`, as arrays)."""
        return self.tube_derivatives(args, True)[2]

    def jacobian_hessian_bounds(self, *args):
        """``(J_lo, J_hi, H_lo, H_hi)``: :meth:`jac_ew_interval` and :meth:`hessian_interval`
        over the box ``args`` as arrays (n, n + d, K) and (n, n + d, n + d, K)."""
        _, (J_lo, J_hi), (H_lo, H_hi) = self.tube_derivatives(args, True)
        return J_lo, J_hi, H_lo, H_hi

    def hessian_interval(self, *args):
        """The Hessian of F over the boxes ``args``: nested lists (n, n + d, n + d)."""
        H_lo, H_hi = self.tube_derivatives(args, True)[2]
        p = H_lo.shape[1]
        return [
            [[unchecked_interval(H_lo[i, a, b], H_hi[i, a, b]) for b in range(p)] for a in range(p)]
            for i in range(self.n)
        ]

    def jac_ew_point(self, *args):
        """The Jacobian of F at the points ``args`` (the midpoint of its enclosure)."""
        lifted = [Interval.lift(np.asarray(a, dtype=float)) for a in args]
        J_lo, J_hi = self.tube_derivatives(lifted, False)[1]
        mid = 0.5 * (J_lo + J_hi)
        return [[mid[i, j] for j in range(mid.shape[1])] for i in range(self.n)]

    def f_natural_interval(self, *args):
        """F over the box by the mean-value form about e = w = 0, where F(0, 0, rho(t)) = 0:
        ``F in J(hull(E, 0), W, R) (E, W)``."""
        n, d = self.n, self.d
        ew = [Interval.lift(a) for a in args[: n + d]]
        if all(np.all(c.lo <= 0) and np.all(c.hi >= 0) for c in ew):
            J_lo, J_hi = self.tube_derivatives(args, False)[1]
        else:
            hulled = [c.hull(0.0) for c in ew] + list(args[n + d :])
            J_lo, J_hi = self.tube_derivatives(hulled, False)[1]
        K = J_lo.shape[-1]
        vec = unchecked_interval(
            np.stack([np.broadcast_to(c.lo, (K,)) for c in ew], axis=1),
            np.stack([np.broadcast_to(c.hi, (K,)) for c in ew], axis=1),
        )
        out = interval_matvec(np.moveaxis(J_lo, -1, 0), np.moveaxis(J_hi, -1, 0), vec)
        return [unchecked_interval(out.lo[:, i], out.hi[:, i]) for i in range(n)]

    def zero_interval(self, *args):
        """d F(0, 0, rho) / d rho along the reference: F(0, 0, rho(t)) = 0 identically."""
        return [[0.0] * (2 * self.k) for _ in range(self.n)]

    def zero_point(self, *args):
        """F(0, 0, rho) = 0."""
        return [0.0] * self.n

    # -- second-order Taylor models of the remainder ---------------------------------------
    def taylor_models(self, e_models, w_models, r_models, shared=None) -> list:
        """Every node as a Taylor model (``tape_taylor.taylor_models``)."""
        return tape_taylor.taylor_models(self, e_models, w_models, r_models, shared)

    def taylor_program(self) -> dict:
        """The remainder's compiled Taylor-model program for the current ``P``
        (``tape_taylor_program.taylor_program``)."""
        key = self.P.tobytes()
        if self._taylor_program is None or self._taylor_program["key"] != key:
            self._taylor_program = taylor_program(self)
        return self._taylor_program

    def remainder_model(self, R, reference_in_time=None) -> tape_taylor.RemainderModel:
        """The linearisation remainder's enclosure over each step of the reference enclosure
        ``R`` ((num_steps, k) Interval; see ``tape_taylor.RemainderModel``)."""
        return tape_taylor.RemainderModel(self, R, reference_in_time)

    def error_dynamics(self) -> ErrorDynamics:
        """The interval method's ``ErrorDynamics`` of this tape."""

        def jac_ew0_interval(*args):
            return self.jac_ew_interval(*args, second=False)

        return ErrorDynamics(
            n=self.n,
            d=self.d,
            k=self.k,
            jac_ew_interval=self.jac_ew_interval,
            jac_ew_point=self.jac_ew_point,
            f0_point=self.zero_point,
            jac_rho0_interval=self.zero_interval,
            nominal_interval=self.nominal_interval,
            f_natural_interval=self.f_natural_interval,
            hessian_interval=self.hessian_interval,
            jacobian_hessian_bounds=self.jacobian_hessian_bounds,
            jac_ew0_interval=jac_ew0_interval,
            guards=[],
            remainder_model=self.remainder_model if self.taylor_remainder else None,
            remainder_in_time=self.taylor_remainder,
        )
