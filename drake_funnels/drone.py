"""The paper's drone: 12-state quadrotor + Mellinger-Kumar controller + seven forward primitives.

    from drake_funnels import drone
    library = drone.primitive_library()             # "x-0.6", ..., "x+0.0", ..., "x+0.6"
    diagram = drone.closed_loop(library["x+0.2"])   # input port "w" (6), output port "x" (12)

States are ``(p, rpy, p', rpy')`` in the primitive-local frame (origin at the primitive's
nominal start, world axes, z up, flight along +y); see ``drake_funnels.systems.quadrotor``.
The disturbance ``w`` is a linear acceleration [m/s^2] (world frame) and a body moment [N m]
(body frame); the paper's admissible box is :data:`DISTURBANCE_BOUND`.

Funnels (``funnel_library``, ``compute_interval_funnel``): the car's validated interval method
(``funnels/interval.py``) on the drone's error dynamics, evaluated by ``_Tape`` (forward-mode
interval AD on the shared expression graph, compiled by ``funnels/dual_kernel.py``; the
Taylor-model remainder by ``funnels/taylor_kernel.py``). What is rigorous: everything the
interval method states (validated steps, outward rounding, libm within 4 ulps), the tape's
own arithmetic (outward-rounded products and sums, see ``_REL``), the enclosure of the
coordinate change and the mean-value tightening of intermediate values, the Taylor models'
arithmetic; what is not: the model itself. The linearisation remainder is bounded by
second-order Taylor models in the error set's shape coordinates and the step's time
(``_Tape.remainder_model``, ``funnels/taylor_model.py``), intersected with the
interval-Hessian forms; the linearisation varies linearly over each step
(``IntervalFunnelConfig.time_varying``). Limitation: the
seven default primitives' funnels (turns up to 0.6 m) validate and compose only for
``FUNNEL_DISTURBANCE_FRACTION`` (80 %) of the paper's disturbance box; the whole box holds for
seven gentler turns, up to 0.24 m (:data:`WHOLE_BOX_PRIMITIVES`; see that constant):

    params = drone.DroneParams(primitives=drone.WHOLE_BOX_PRIMITIVES)
    library = drone.funnel_library(params=params, disturbance_fraction=1.0)  # ~3 min, cached
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial, Trajectory

from drake_funnels.funnels.validation import check_nominal_follows_reference, nominal_expressions
from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary
from drake_funnels.primitives.drone_primitives import DronePrimitiveConfig, drone_primitive_library
from drake_funnels.systems.closed_loop import build_closed_loop
from drake_funnels.systems.mellinger import MellingerController, MellingerGains
from drake_funnels.systems.quadrotor import (
    NUM_DISTURBANCES,
    NUM_STATES,
    QuadrotorParams,
    QuadrotorPlant,
)

#: The paper's admissible disturbance box (Sec. VI-B): |w[0:3]| <= 0.1 m/s^2 (linear
#: acceleration, world frame), |w[3:6]| <= 0.025 N m (body moment, body frame).
DISTURBANCE_BOUND = np.array([0.1, 0.1, 0.1, 0.025, 0.025, 0.025])

#: Largest integrator step in :func:`simulate` [s].
MAX_STEP = 0.01

#: Step of the batched twin when verifying the drone's funnels [s]. The attitude loop (wR =
#: 60 rad/s) is stiff for RK3 at the twin's default 1/256 s; at 1/1024 s the verifier's
#: error-controlled reruns agree within its 1e-4 (docs/soundness.md, 'The twin's step').
VERIFICATION_STEP = 1.0 / 1024.0


@dataclass(frozen=True)
class DroneParams:
    """Everything that defines the drone's closed loops."""

    quadrotor: QuadrotorParams = field(default_factory=QuadrotorParams)
    gains: MellingerGains = field(default_factory=MellingerGains)
    primitives: DronePrimitiveConfig = field(default_factory=DronePrimitiveConfig)


def primitive_library(params: DroneParams | None = None) -> PrimitiveLibrary:
    """The seven forward primitives, in order of lateral offset."""
    params = params if params is not None else DroneParams()
    return drone_primitive_library(params.primitives, params.quadrotor)


def closed_loop(
    primitive: MotionPrimitive,
    params: DroneParams | None = None,
    reference_as_input: bool = False,
) -> Diagram:
    """The quadrotor tracking ``primitive`` with the Mellinger-Kumar controller, as a Diagram.

    Ports: input "w" (6; see the module docstring), output "x" (12) in the primitive-local
    frame. With ``reference_as_input=True`` the diagram exports the controller's reference
    input as port "r" (20: flat outputs (x, y, z, yaw) and four derivatives, order-major)
    instead of generating it, which makes it time-invariant; the funnel methods build
    ``f(x, w, r)`` from this form.
    """
    params = params if params is not None else DroneParams()
    return build_closed_loop(
        "drone_closed_loop",
        QuadrotorPlant(params.quadrotor),
        MellingerController(params.gains, params.quadrotor),
        primitive,
        reference_as_input,
        plant_name="quadrotor",
    )


def piecewise_constant_disturbance(
    breaks: np.ndarray, values: np.ndarray, bound: np.ndarray = DISTURBANCE_BOUND
) -> PiecewisePolynomial:
    """A zero-order-hold disturbance: ``values[:, k]`` (6) holds on ``[breaks[k], breaks[k+1])``.

    ``values`` has shape (6, len(breaks) - 1), inside the box ``|w| <= bound``.
    """
    breaks = np.asarray(breaks, dtype=float)
    values = np.asarray(values, dtype=float)
    if breaks.ndim != 1 or breaks.size < 2 or np.any(np.diff(breaks) <= 0):
        raise ValueError(f"breaks must be increasing with at least 2 entries, got {breaks!r}")
    if values.shape != (NUM_DISTURBANCES, breaks.size - 1):
        raise ValueError(
            f"values must have shape ({NUM_DISTURBANCES}, {breaks.size - 1}), got {values.shape}"
        )
    excess = np.abs(values) - np.asarray(bound)[:, None]
    if np.any(excess > 1e-12 * np.abs(values).max()):
        i, k = np.unravel_index(np.argmax(excess), excess.shape)
        raise ValueError(
            f"disturbance values[{i}, {k}] = {float(values[i, k])!r} exceeds {float(bound[i])!r}"
        )
    # ZeroOrderHold takes one sample per break; the last one is never used.
    return PiecewisePolynomial.ZeroOrderHold(breaks, np.hstack([values, values[:, -1:]]))


def simulate(
    primitive: MotionPrimitive,
    disturbance: Trajectory | np.ndarray | None = None,
    x0: np.ndarray | None = None,
    params: DroneParams | None = None,
    times: np.ndarray | None = None,
    accuracy: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate the closed loop over the primitive; returns ``(times, states)``, states (N, 12).

    ``disturbance`` is None (zero), a constant 6-vector, or a 6-row Trajectory of time.
    ``x0`` defaults to the nominal start. Integration: Drake's error-controlled
    ``RungeKutta3Integrator`` at target accuracy ``accuracy`` (steps <= MAX_STEP); ``times``
    (default 101 points on [0, duration]) are hit exactly.
    """
    times = np.linspace(0, primitive.duration, 101) if times is None else np.asarray(times)
    x0 = primitive.nominal_state(0.0) if x0 is None else np.asarray(x0, dtype=float)
    if x0.shape != (NUM_STATES,):
        raise ValueError(f"x0 must have shape ({NUM_STATES},), got {x0.shape}")
    builder = DiagramBuilder()
    loop = builder.AddSystem(closed_loop(primitive, params))
    if disturbance is None:
        disturbance = np.zeros(NUM_DISTURBANCES)
    if isinstance(disturbance, Trajectory):
        if disturbance.rows() != NUM_DISTURBANCES or disturbance.cols() != 1:
            raise ValueError(
                f"disturbance trajectory must be {NUM_DISTURBANCES}x1, got "
                f"{disturbance.rows()}x{disturbance.cols()}"
            )
        source = builder.AddSystem(TrajectorySource(disturbance))
    else:
        w = np.asarray(disturbance, dtype=float)
        if w.shape != (NUM_DISTURBANCES,):
            raise ValueError(f"disturbance must have shape ({NUM_DISTURBANCES},), got {w!r}")
        source = builder.AddSystem(ConstantVectorSource(w))
    builder.Connect(source.get_output_port(), loop.GetInputPort("w"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    integrator = ResetIntegratorFromFlags(simulator, "runge_kutta3", MAX_STEP)
    integrator.set_target_accuracy(accuracy)
    context = simulator.get_mutable_context()
    context.SetTime(times[0])
    context.SetContinuousState(x0)
    simulator.Initialize()
    output = loop.GetOutputPort("x")
    loop_context = loop.GetMyContextFromRoot(context)
    states = np.empty((times.size, NUM_STATES))
    for k, t in enumerate(times):
        simulator.AdvanceTo(t)
        states[k] = output.Eval(loop_context)
    return times, states


# -- funnels ----------------------------------------------------------------------------------
def nominal_state_from_reference(r: list, gravity: float = 9.81) -> list:
    """The nominal state (12) as a function of the controller's reference (20: flat outputs
    and four derivatives, order-major), in SymPy; used by the interval funnel method.

    Differential flatness exactly as the controller's feed-forward
    (``quadrotor.differential_flatness``): ``t = p'' + g e3``, ``z_B = t / |t|``, ``x_B``
    perpendicular to ``y_C = (-sin yaw, cos yaw, 0)``. In the yaw frame ``t`` reads
    ``|t| (sin(pitch) cos(roll), -sin(roll), cos(pitch) cos(roll))``, so
    ``roll = atan2(-t . y_C, sqrt((t . x_C)^2 + t_z^2))``, ``pitch = atan2(t . x_C, t_z)``
    (valid for |roll|, |pitch| < pi/2, i.e. ``t_z > 0``), and ``rpy' = N(rpy)^-1 omega_B``
    with ``omega_B`` from the jerk. At ``x = nominal(r)`` the closed loop's vector field equals
    the nominal's time derivative, so ``F(0, 0, rho(t)) = 0`` along every reference.
    """
    import sympy

    if len(r) != 20:
        raise ValueError(f"the drone's reference has 20 entries, got {len(r)}")
    yaw, yaw_d = r[3], r[7]
    t = sympy.Matrix([r[8], r[9], r[10] + gravity])
    t_d = sympy.Matrix([r[12], r[13], r[14]])
    cy, sy = sympy.cos(yaw), sympy.sin(yaw)
    x_C = sympy.Matrix([cy, sy, 0])
    y_C = sympy.Matrix([-sy, cy, 0])
    tau = sympy.sqrt(t.dot(t))
    z_B = t / tau
    x_B = y_C.cross(z_B)
    x_B = x_B / sympy.sqrt(x_B.dot(x_B))
    y_B = z_B.cross(x_B)
    a, b = t.dot(x_C), t.dot(y_C)
    roll = sympy.atan2(-b, sympy.sqrt(a**2 + t[2] ** 2))
    pitch = sympy.atan2(a, t[2])
    w1 = -y_B.dot(t_d) / tau
    w2 = x_B.dot(t_d) / tau
    w3 = (w2 * z_B.dot(y_C) + yaw_d * x_B.dot(x_C)) / y_B.dot(y_C)
    sr, cr = sympy.sin(roll), sympy.cos(roll)
    sp, cp = sympy.sin(pitch), sympy.cos(pitch)
    roll_d = w1 + sr * sp / cp * w2 + cr * sp / cp * w3
    pitch_d = cr * w2 - sr * w3
    yaw_rate = sr / cp * w2 + cr / cp * w3
    return [*r[0:3], roll, pitch, yaw, *r[4:7], roll_d, pitch_d, yaw_rate]


class _Dual:
    """Value, gradient (p, K) and Hessian (its upper triangle, (p (p + 1) / 2, K), see
    ``_triangle``) as Intervals; None where identically 0."""

    __slots__ = ("v", "g", "H")

    def __init__(self, v, g=None, H=None):
        self.v, self.g, self.H = v, g, H


def _iv(lo, hi=None):
    from drake_funnels.funnels.interval_arithmetic import Interval

    obj = object.__new__(Interval)
    obj.lo, obj.hi = lo, lo if hi is None else hi
    return obj


#: Outward rounding of the tape's fast interval operations: a correctly rounded product or
#: sum ``r`` differs from the exact value by at most half an ulp, ``<= 2^-53 |r|`` (plus
#: 2^-1075 for subnormals); moving each end by ``2^-51 |r| + 1e-300`` outward (the move itself
#: rounded to nearest) therefore encloses the exact value.
_REL, _ABS = 2.0**-51, 1e-300


def _fmul(a, b):
    """Interval product, rounded outward like ``Interval.__mul__`` but without its
    allocations (the Hessian arrays are large)."""
    p1, p2, p3, p4 = a.lo * b.lo, a.lo * b.hi, a.hi * b.lo, a.hi * b.hi
    lo = np.minimum(np.minimum(p1, p2), np.minimum(p3, p4))
    hi = np.maximum(np.maximum(p1, p2), np.maximum(p3, p4))
    return _iv(lo - (np.abs(lo) * _REL + _ABS), hi + (np.abs(hi) * _REL + _ABS))


def _fadd(a, b):
    lo, hi = a.lo + b.lo, a.hi + b.hi
    return _iv(lo - (np.abs(lo) * _REL + _ABS), hi + (np.abs(hi) * _REL + _ABS))


def _add_opt(a, b):
    if a is None:
        return b
    return a if b is None else _fadd(a, b)


_TRIANGLES: dict = {}


def _triangle(p: int):
    """``(I, J, FULL)`` for Hessians stored as their upper triangle, (p (p + 1) / 2, K): entry
    t holds H[I[t], J[t]] (I <= J); ``H[FULL]`` is the full (p, p, K) array."""
    if p not in _TRIANGLES:
        I, J = np.triu_indices(p)
        full = np.empty((p, p), dtype=np.intp)
        full[I, J] = full[J, I] = np.arange(len(I))
        _TRIANGLES[p] = (I, J, full)
    return _TRIANGLES[p]


def _full_hessian(H, p: int):
    """The full (p, p, K) Interval of a triangle-stored Hessian (``_triangle``)."""
    full = _triangle(p)[2]
    return _iv(H.lo[full], H.hi[full])


def _take(a, index):
    return _iv(a.lo[index], a.hi[index])


def _dual_mul(a: _Dual, b: _Dual, second: bool) -> _Dual:
    v = _fmul(a.v, b.v)
    g = _add_opt(None if b.g is None else _fmul(a.v, b.g), None if a.g is None else _fmul(b.v, a.g))
    H = None
    if second:
        H = _add_opt(
            None if b.H is None else _fmul(a.v, b.H), None if a.H is None else _fmul(b.v, a.H)
        )
        if a.g is not None and b.g is not None:
            # (a_i b_j + a_j b_i) on the triangle: the sum the full array's cross + cross'
            # forms, in the same order (so the same floating-point values)
            I, J, _ = _triangle(a.g.lo.shape[0])
            cross = _fadd(_fmul(_take(a.g, I), _take(b.g, J)), _fmul(_take(a.g, J), _take(b.g, I)))
            H = _add_opt(H, cross)
    return _Dual(v, g, H)


def _dual_unary(u: _Dual, value, d1, d2, second: bool) -> _Dual:
    """f(u) with f(U) = value, f'(U) = d1, f''(U) = d2 (callables, evaluated lazily)."""
    if u.g is None:
        return _Dual(value())
    f1 = d1()
    g = _fmul(f1, u.g)
    H = None
    if second:
        I, J, _ = _triangle(u.g.lo.shape[0])
        H = _fmul(_fmul(_take(u.g, I), _take(u.g, J)), d2())
        if u.H is not None:
            H = _fadd(H, _fmul(f1, u.H))
    return _Dual(value(), g, H)


def _isum(x, axis: int = 0):
    """Sum of an Interval along ``axis``, rounded outward."""
    m = x.lo.shape[axis]
    slack = (m + 2) * np.finfo(float).eps * np.maximum(np.abs(x.lo), np.abs(x.hi)).sum(axis=axis)
    return _iv(
        np.nextafter(x.lo.sum(axis=axis) - slack, -np.inf),
        np.nextafter(x.hi.sum(axis=axis) + slack, np.inf),
    )


def _intersect(a, b):
    """a intersected with b where they overlap (both enclose the same quantity; where rounding
    left them disjoint, a is kept)."""
    lo, hi = np.maximum(a.lo, b.lo), np.minimum(a.hi, b.hi)
    bad = lo > hi
    if np.any(bad):
        lo, hi = np.where(bad, a.lo, lo), np.where(bad, a.hi, hi)
    return _iv(lo, hi)


def _stack_list(xs: list, lo: bool) -> np.ndarray:
    from drake_funnels.funnels.interval_arithmetic import Interval

    xs = [Interval.lift(x) for x in xs]
    shape = np.broadcast_shapes(*[np.shape(x.lo) for x in xs])
    return np.stack([np.broadcast_to(x.lo if lo else x.hi, shape) for x in xs])


def _point_combination(P: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """``P z`` for z in the interval [lo, hi] (leading axis of length n), rounded outward:
    the sum of n products is exact up to ``n eps`` times the sum of their magnitudes."""
    pos, neg = np.maximum(P, 0.0), np.minimum(P, 0.0)
    out_lo = np.tensordot(pos, lo, axes=1) + np.tensordot(neg, hi, axes=1)
    out_hi = np.tensordot(pos, hi, axes=1) + np.tensordot(neg, lo, axes=1)
    slack = (
        (P.shape[1] + 2)
        * np.finfo(float).eps
        * np.tensordot(np.abs(P), np.maximum(np.abs(lo), np.abs(hi)), axes=1)
    )
    return np.nextafter(out_lo - slack, -np.inf), np.nextafter(out_hi + slack, np.inf)


def _post_order(root, done: dict, children, visit) -> None:
    """Calls ``visit(node)`` on every node under ``root`` not yet in ``done``, children first
    (iteratively: the closed loop's expression graph is too deep for recursion); ``visit``
    must enter the node into ``done``."""
    stack = [root]
    while stack:
        top = stack[-1]
        if top in done:
            stack.pop()
            continue
        pending = [a for a in children(top) if a not in done]
        if pending:
            stack.extend(pending)
            continue
        stack.pop()
        visit(top)


class _Tape:
    """The closed loop's error dynamics ``e' = F(e, w, rho)`` as a straight-line program over
    the SymPy DAG (shared subexpressions evaluated once), evaluated with forward-mode
    automatic differentiation (first and second order) in interval arithmetic.

    ``prepare_error_dynamics`` in ``funnels/interval.py`` differentiates the SymPy expression
    trees themselves, which for the quadrotor (rpy'' is ~1e5 operations as a tree, ~400 as a
    DAG) did not finish in 10 minutes; this evaluates the same expressions in milliseconds.

    The tube bounds (values, gradients, Hessians over a tube, :meth:`_cached`) run as one
    compiled program by default (``compiled_duals``, ``funnels.dual_kernel``: the arithmetic of
    :meth:`evaluate_nodes` and ``_tighten``, only the gradient and Hessian entries that are
    not identically zero computed); :meth:`evaluate_nodes` stays the reference the tests
    compare it with.

    Coordinates: the tape's inputs and outputs are ``y = P e`` for an invertible ``P``
    (``set_transform``; ``P^-1`` enclosed rigorously), so that ``funnels.interval`` works on
    well-scaled boxes. Rigour: every operation is an interval operation rounded outward
    (``_fmul``, ``_fadd``, the ``interval_arithmetic`` functions for sqrt, sin, cos, atan2);
    the value, gradient and Hessian of every node enclose the true ranges over the input box,
    and ``_tighten`` intersects each with its mean-value form about ``e = w = 0``, which keeps
    that property (``mean_value_nodes``; about 3x narrower Jacobians in the angular rows).
    """

    def __init__(self, dynamics, nominal_map, transform=None):
        import sympy

        from drake_funnels.funnels.interval_arithmetic import LAMBDIFY_MODULE

        symbols, exprs = dynamics.sympy_form()
        n, d, k = dynamics.num_states, dynamics.num_disturbances, dynamics.num_reference
        self.n, self.d, self.k = n, d, k
        xs, ws, rs = symbols[:n], symbols[n : n + d], symbols[n + d :]
        es = sympy.symbols(f"e0:{n}")
        #: x_nom(r), the nominal state of a reference (SymPy in, SymPy or floats out).
        self.nominal_map = nominal_map
        xnom = nominal_expressions(nominal_map, rs, n)
        self._nominal = sympy.lambdify(list(rs), xnom, modules=[LAMBDIFY_MODULE], cse=True)
        self.set_transform(np.eye(n) if transform is None else transform)
        #: Tighten every node by its mean-value form about e = w = 0 (see ``_tighten``).
        self.mean_value_nodes = True
        #: Also bound the linearisation remainder by second-order Taylor models in the error
        #: set's shape coordinates (``remainder_model``).
        self.taylor_remainder = True
        #: Run the remainder's Taylor-model additions and products one step at a time as one
        #: compiled program (``funnels.taylor_kernel``; False: ``TaylorModel``'s numpy code,
        #: the same arithmetic, about 30x slower on the drone).
        self.compiled_remainder = True
        #: Evaluate the tube bounds' values, gradients and Hessians as one compiled program
        #: (``funnels.dual_kernel``; False: :meth:`evaluate_nodes`' numpy code, the same
        #: arithmetic).
        self.compiled_duals = True

        def nominal_interval(*r):
            return self.to_y(self.nominal_state_interval(*r))

        self.nominal_interval = nominal_interval
        # Substitute x = x_nom(r) + e on the DAG (memoised, so shared nodes stay shared).
        memo = {x: xn + e for x, xn, e in zip(xs, xnom, es, strict=True)}

        def substitute(node):
            def build(top):
                memo[top] = top.func(*[memo[a] for a in top.args]) if top.args else top

            _post_order(node, memo, lambda top: top.args, build)
            return memo[node]

        outputs = [substitute(e) for e in exprs]
        # Topological order of the new DAG.
        index: dict = {}
        self.ops: list = []
        inputs = {s: ("e", i) for i, s in enumerate(es)}
        inputs |= {s: ("w", j) for j, s in enumerate(ws)}
        inputs |= {s: ("r", j) for j, s in enumerate(rs)}

        def children(top):  # a power's exponent is a constant of the op, not a node
            return [top.base] if isinstance(top, sympy.Pow) else top.args

        def emit(top):
            index[top] = len(self.ops)
            self.ops.append(self._op(top, inputs, index, sympy))

        for out in outputs:
            _post_order(out, index, children, emit)
        self.outputs = [index[o] for o in outputs]
        #: Per node: whether it depends on e or w (else on the reference only).
        self.depends_on_error = self._depends_on_error()
        self._cache: dict = {}
        self._dual_program_cache: dict | None = None

    # -- the linear change of coordinates y = P e ----------------------------------------
    def set_transform(self, P) -> None:
        """Use the coordinates ``y = P e`` (P: (n, n) floats, invertible). ``P^-1`` is enclosed
        rigorously: ``X = inv(P)`` in floating point, ``R = I - P X`` bounded with rounding,
        and ``|P^-1 - X| <= ||X|| r / (1 - r)`` entrywise for ``r = ||R||_inf < 1``."""
        P = np.array(P, dtype=float)
        n = self.n
        if P.shape != (n, n) or not np.all(np.isfinite(P)):
            raise ValueError(f"transform must be a finite ({n}, {n}) matrix, got shape {P.shape}")
        from drake_funnels.funnels.taylor_model import inverse_enclosure

        X, delta = inverse_enclosure(P, "transform")
        self.P, self.X = P, X
        self.Q = _iv(np.nextafter(X - delta, -np.inf), np.nextafter(X + delta, np.inf))
        self.Q_delta = float(delta)
        self._cache = {}

    def nominal_state_interval(self, *r) -> list:
        """x_nom(r) (state coordinates) over intervals r."""
        from drake_funnels.funnels.interval_arithmetic import Interval

        return [Interval.lift(v) for v in self._nominal(*r)]

    def to_y(self, xs: list) -> list:
        """``P x`` for a list of n Intervals (each scalar or (K,)), rounded outward."""
        lo, hi = _point_combination(self.P, _stack_list(xs, lo=True), _stack_list(xs, lo=False))
        return [_iv(lo[i], hi[i]) for i in range(self.n)]

    def to_e(self, ys: list) -> list:
        """``P^-1 y`` for a list of n Intervals, with the enclosure Q of ``P^-1``."""
        from drake_funnels.funnels.interval_arithmetic import Interval

        ys = [Interval.lift(y) for y in ys]
        out = []
        for i in range(self.n):
            acc = None
            for j in range(self.n):
                q = _iv(self.Q.lo[i, j], self.Q.hi[i, j])
                if self.Q.lo[i, j] == 0.0 and self.Q.hi[i, j] == 0.0:
                    continue
                term = q * ys[j]
                acc = term if acc is None else acc + term
            out.append(acc if acc is not None else Interval(np.zeros_like(ys[0].lo)))
        return out

    @staticmethod
    def _op(node, inputs, index, sympy):
        if node in inputs:
            return ("input", *inputs[node])
        if isinstance(node, sympy.Rational) and not isinstance(node, sympy.Integer):
            return ("rational", int(node.p), int(node.q))
        if node.is_Number:
            value = float(node)
            if isinstance(node, sympy.Float) and node._prec > 53:
                raise NotImplementedError(f"constant {node} is not a double")
            return ("const", value)
        if isinstance(node, sympy.Add):
            return ("add", [index[a] for a in node.args])
        if isinstance(node, sympy.Mul):
            return ("mul", [index[a] for a in node.args])
        if isinstance(node, sympy.Pow):
            if not node.exp.is_Rational or node.exp.q not in (1, 2):
                raise NotImplementedError(f"power {node.exp} in the closed loop")
            return ("pow", index[node.base], int(node.exp.p), int(node.exp.q))
        for f in ("sin", "cos", "atan2"):
            if isinstance(node, getattr(sympy, f)):
                return (f, [index[a] for a in node.args])
        raise NotImplementedError(f"{type(node).__name__} in the closed loop's dynamics")

    def evaluate(self, e_cols, w_cols, r_cols, second: bool, centre=None) -> list:
        """Output duals (n) for e, w, r given as lists of Intervals or numbers, each scalar or
        of shape (K,). With ``centre`` (every node's dual at e = w = 0 from
        :meth:`evaluate_nodes`), each node is tightened by its mean-value form, see
        :meth:`_tighten`."""
        lift = self.evaluate_nodes(e_cols, w_cols, r_cols, second, centre)
        return [lift[o] for o in self.outputs]

    def evaluate_nodes(
        self, e_cols, w_cols, r_cols, second: bool, centre=None, reference_only: bool = False
    ) -> list:
        """Every node's dual (see :meth:`evaluate`); with ``reference_only``, only those of
        the nodes that do not depend on e or w (None for the others)."""
        from drake_funnels.funnels.interval_arithmetic import (
            Interval,
            iatan2,
            icos,
            isin,
            isqrt,
        )

        y_cols = [Interval.lift(c) for c in e_cols]
        e_cols = self.to_e(y_cols)
        cols = {"e": e_cols, "w": w_cols, "r": r_cols}
        sizes = [np.size(Interval.lift(c).lo) for c in (*e_cols, *w_cols, *r_cols)]
        K = max(sizes)
        p = self.n + self.d
        Z = None
        if centre is not None:  # the box of (y, w), (p, K)
            zs = [*y_cols, *[Interval.lift(c) for c in w_cols]]
            Z = _iv(
                np.stack([np.broadcast_to(z.lo, (K,)) for z in zs]),
                np.stack([np.broadcast_to(z.hi, (K,)) for z in zs]),
            )
        lift = [None] * len(self.ops)
        for t, op in enumerate(self.ops):
            if reference_only and self.depends_on_error[t]:
                continue
            kind = op[0]
            if kind == "input":
                col = Interval.lift(cols[op[1]][op[2]])
                v = _iv(np.broadcast_to(col.lo, (K,)), np.broadcast_to(col.hi, (K,)))
                g = H = None
                if op[1] == "w":
                    seed = np.zeros((p, K))
                    seed[self.n + op[2]] = 1.0
                    g = _iv(seed, seed)
                elif op[1] == "e":  # d e_i / d y = row i of P^-1
                    seed_lo, seed_hi = np.zeros((p, K)), np.zeros((p, K))
                    seed_lo[: self.n] = self.Q.lo[op[2]][:, None]
                    seed_hi[: self.n] = self.Q.hi[op[2]][:, None]
                    g = _iv(seed_lo, seed_hi)
                lift[t] = _Dual(v, g, None)
            elif kind == "const":
                lift[t] = _Dual(_iv(np.full(K, op[1])))
            elif kind == "rational":
                lift[t] = _Dual(Interval(np.full(K, float(op[1]))) / float(op[2]))
            elif kind == "add":
                args = [lift[a] for a in op[1]]
                v = args[0].v
                g, H = args[0].g, args[0].H
                for a in args[1:]:
                    v = _fadd(v, a.v)
                    g = _add_opt(g, a.g)
                    H = _add_opt(H, a.H) if second else None
                lift[t] = _Dual(v, g, H)
            elif kind == "mul":
                args = [lift[a] for a in op[1]]
                out = args[0]
                for a in args[1:]:
                    out = _dual_mul(out, a, second)
                lift[t] = out
            elif kind == "pow":
                u = lift[op[1]]
                num, den = op[2], op[3]
                lift[t] = self._pow(u, num, den, second, isqrt)
            elif kind in ("sin", "cos"):
                u = lift[op[1][0]]
                s = 1.0 if kind == "sin" else -1.0
                f, fp = (isin, icos) if kind == "sin" else (icos, isin)
                lift[t] = _dual_unary(
                    u,
                    lambda u=u, f=f: f(u.v),
                    lambda u=u, fp=fp, s=s: fp(u.v) * s,
                    lambda u=u, f=f: -f(u.v),
                    second,
                )
            elif kind == "atan2":
                y, x = (lift[a] for a in op[1])
                if y.g is not None or x.g is not None:
                    raise NotImplementedError("atan2 of the state in the closed loop")
                lift[t] = _Dual(iatan2(y.v, x.v))
            if Z is not None and kind != "input":
                self._tighten(lift[t], centre[t], Z, second)
        return lift

    def _dual_program(self) -> dict:
        """The error-dependent nodes of :meth:`evaluate_nodes` as a ``funnels.dual_kernel``
        program (n-ary additions and products as chains in the tape's order, as there; one
        slot per node, then the chains' intermediate results). Returns a dict: ``program``,
        ``has_g``, ``has_H`` (per slot), ``reference`` (the reference-only nodes' slots),
        ``outputs``, ``num_tightened``."""
        if self._dual_program_cache is not None:
            return self._dual_program_cache
        from drake_funnels.funnels import dual_kernel as dk

        dep = self.depends_on_error
        n, p = self.n, self.n + self.d
        full = _triangle(p)[2]
        # Per slot: the gradient entries and Hessian triangle entries that are not identically
        # zero (e_i depends on every y, w_j on itself).
        g_sets: list = [set() for _ in self.ops]
        h_sets: list = [set() for _ in self.ops]
        rows: list = []
        tightened = 0

        def pairs(a: set, b: set) -> set:
            return {int(full[i, j]) for i in a for j in b}

        def new_slot() -> int:
            g_sets.append(set())
            h_sets.append(set())
            return len(g_sets) - 1

        def emit(code, dst, a, b=0, num=0, den=0, c=-1):
            if code == dk.COPY:
                g, h = g_sets[a], h_sets[a]
            elif code == dk.ADD:
                g, h = g_sets[a] | g_sets[b], h_sets[a] | h_sets[b]
            elif code == dk.MUL:
                g = g_sets[a] | g_sets[b]
                h = h_sets[a] | h_sets[b] | pairs(g_sets[a], g_sets[b])
            else:  # unary
                g, h = g_sets[a], h_sets[a] | pairs(g_sets[a], g_sets[a])
            g_sets[dst], h_sets[dst] = g, h
            rows.append((code, dst, a, b, num, den, c))

        for t, op in enumerate(self.ops):
            if not dep[t]:
                continue
            kind = op[0]
            if kind == "input":
                g_sets[t] = set(range(n)) if op[1] == "e" else {n + op[2]}
                rows.append((dk.INPUT_E if op[1] == "e" else dk.INPUT_W, t, op[2], 0, 0, 0, -1))
                continue
            if kind in ("add", "mul"):
                code = dk.ADD if kind == "add" else dk.MUL
                args = op[1]
                if len(args) == 1:
                    emit(dk.COPY, t, args[0], c=tightened)
                acc = args[0]
                for i, b in enumerate(args[1:]):
                    last = i == len(args) - 2
                    dst = t if last else new_slot()
                    emit(code, dst, acc, b, c=tightened if last else -1)
                    acc = dst
            elif kind == "pow":
                num, den = op[2], op[3]
                if num == den:
                    emit(dk.COPY, t, op[1], c=tightened)
                else:
                    emit(dk.POW, t, op[1], 0, num, den, c=tightened)
            elif kind in ("sin", "cos"):
                emit(dk.SIN if kind == "sin" else dk.COS, t, op[1][0], c=tightened)
            else:
                raise NotImplementedError(f"{kind} of the state in the closed loop")
            tightened += 1

        def csr(sets):
            ptr = np.cumsum([0] + [len(x) for x in sets]).astype(np.int64)
            idx = np.array([j for x in sets for j in sorted(x)], dtype=np.int64)
            return ptr, idx

        self._dual_program_cache = {
            "program": np.array(rows, dtype=np.int64).reshape(-1, 7),
            "has_g": np.array([bool(x) for x in g_sets], dtype=np.bool_),
            "has_H": np.array([bool(x) for x in h_sets], dtype=np.bool_),
            "g_pattern": csr(g_sets),
            "h_pattern": csr(h_sets),
            "reference": np.array([t for t in range(len(self.ops)) if not dep[t]], np.int64),
            "outputs": np.array(self.outputs, dtype=np.int64),
            "num_tightened": tightened,
        }
        return self._dual_program_cache

    def _compiled_duals(self, e_cols, w_cols, r_cols, second: bool, centre: bool):
        """The outputs' gradients (n, p, K) and Hessian triangles (n, p (p + 1) / 2, K; None
        without ``second``) as :meth:`evaluate` computes them (with ``centre``: each node
        tightened by its mean-value form about e = w = 0), run by ``funnels.dual_kernel``."""
        from drake_funnels.funnels import dual_kernel as dk
        from drake_funnels.funnels.interval_arithmetic import Interval

        prog = self._dual_program()
        n, d = self.n, self.d
        p = n + d
        y_cols = [Interval.lift(c) for c in e_cols]
        w_cols = [Interval.lift(c) for c in w_cols]
        reference = self.evaluate_nodes(y_cols, w_cols, r_cols, False, reference_only=True)
        sizes = [np.size(Interval.lift(c).lo) for c in (*y_cols, *w_cols, *r_cols)]
        K = max(sizes)

        def rows(intervals):  # (len, K) arrays of lo and hi
            if not intervals:
                return np.zeros((0, K)), np.zeros((0, K))
            lo = np.stack([np.broadcast_to(c.lo, (K,)) for c in intervals])
            hi = np.stack([np.broadcast_to(c.hi, (K,)) for c in intervals])
            return np.ascontiguousarray(lo), np.ascontiguousarray(hi)

        ref_lo, ref_hi = rows([reference[t].v for t in prog["reference"]])
        W_lo, W_hi = rows(w_cols)
        I, J, full = _triangle(p)
        tri_I, tri_J = I.astype(np.int64), J.astype(np.int64)
        full = full.astype(np.int64)
        C = prog["num_tightened"]
        outputs = prog["outputs"]
        none2, none3 = np.zeros((1, 1)), np.zeros((1, 1, 1))  # arrays a pass does not use

        def run(E, W, second, tighten, Z, cv, cg, store):
            og = np.empty((len(outputs), p, K)), np.empty((len(outputs), p, K))
            tri = (len(outputs), len(tri_I), K)
            oh = (np.empty(tri), np.empty(tri)) if second else (none3, none3)
            sv = (np.empty((C, K)), np.empty((C, K))) if store else (none2, none2)
            sg = (np.empty((C, p, K)), np.empty((C, p, K))) if store else (none3, none3)
            dk.run_duals(
                prog["program"], prog["has_g"], prog["has_H"], *prog["g_pattern"],
                *prog["h_pattern"], prog["reference"],
                ref_lo, ref_hi, *E, *W, self.Q.lo, self.Q.hi, tri_I, tri_J, full,
                second, tighten, *Z, *cv, *cg, store, *sv, *sg,
                outputs, *og, *oh,
            )  # fmt: skip
            return og, (oh if second else None), sv, sg

        E = rows(self.to_e(y_cols))
        if centre:
            E0 = rows(self.to_e([_iv(np.zeros(1))] * n))
            zero_w = (np.zeros((d, K)), np.zeros((d, K)))
            _, _, sv, sg = run(E0, zero_w, False, False, (none2, none2), (none2, none2),
                               (none3, none3), True)  # fmt: skip
            Z = rows([*y_cols, *w_cols])
            og, oh, _, _ = run(E, (W_lo, W_hi), second, True, Z, sv, sg, False)
        else:
            og, oh, _, _ = run(E, (W_lo, W_hi), second, False, (none2, none2),
                               (none2, none2), (none3, none3), False)  # fmt: skip
        return og, oh

    @staticmethod
    def _tighten(node: _Dual, at_zero: _Dual, Z, second: bool) -> None:
        """Intersects a node's value (and gradient) with its mean-value form about z = 0:
        ``u(z) in u(0) + grad u(Z) . Z`` and ``grad u(z) in grad u(0) + H_u(Z) Z`` for every z in
        the box Z (which holds 0, so the segment [0, z] lies in Z). ``grad u(Z)`` and
        ``H_u(Z)`` are this pass's enclosures over Z, ``u(0)``, ``grad u(0)`` the first pass's
        at z = 0 (with the reference over its own interval). Both sides enclose the true range,
        so does their intersection; later nodes then use the tighter ranges."""
        if node.g is None:
            return
        node.v = _intersect(node.v, _fadd(at_zero.v, _isum(_fmul(node.g, Z))))
        if second and node.H is not None:
            slope = _isum(
                _fmul(_full_hessian(node.H, len(Z.lo)), _iv(Z.lo[None], Z.hi[None])), axis=1
            )
            base = at_zero.g if at_zero.g is not None else _iv(np.zeros_like(slope.lo))
            node.g = _intersect(node.g, _fadd(base, slope))

    @staticmethod
    def _pow(u: _Dual, num: int, den: int, second: bool, isqrt) -> _Dual:
        def power(x, a_num):  # x^(a_num / den), den in (1, 2)
            if den == 1:
                return x**a_num
            root = isqrt(x)
            out = root ** abs(a_num)
            return out.reciprocal() if a_num < 0 else out

        if num == den:
            return u
        a = num / den
        return _dual_unary(
            u,
            lambda: power(u.v, num),
            lambda: power(u.v, num - den) * a,
            lambda: power(u.v, num - 2 * den) * (a * (a - 1.0)),
            second,
        )

    # -- the ErrorDynamics callables ----------------------------------------------------
    def _split(self, args):
        n, d, k = self.n, self.d, self.k
        return list(args[:n]), list(args[n : n + d]), list(args[n + d : n + d + k])

    def _cached(self, args, second: bool):
        key = tuple(id(a) for a in args)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is not None and (hit[2] is not None or not second):
            return hit
        from drake_funnels.funnels.interval_arithmetic import Interval

        e, w, r = self._split(args)
        try:
            use_centre = self.mean_value_nodes and all(
                np.all(Interval.lift(a).lo <= 0) and np.all(Interval.lift(a).hi >= 0)
                for a in (*e, *w)
            )
            if self.compiled_duals:
                (g_lo, g_hi), h_tri = self._compiled_duals(e, w, r, second, use_centre)
            else:
                centre = None
                if use_centre:
                    zero = [_iv(np.zeros(1))] * len(e)
                    centre = self.evaluate_nodes(zero, [0.0] * len(w), r, second=False)
                duals = self.evaluate(e, w, r, second, centre)
                g_lo, g_hi, h_tri = self._numpy_duals(duals, second)
        except ValueError as err:
            # sqrt / division over a box reaching zero: the tube blew up. A ValueError, so that
            # funnels.interval falls back from an (unvalidated) prediction pass to growing the
            # tubes step by step, and reports FunnelBlowUpError from the rigorous pass.
            raise ValueError(
                f"the drone's error dynamics are undefined over a tube: {err}"
            ) from err
        p = self.n + self.d
        # y' = P e': the Jacobian and Hessian in y are P times those of e' in y (exact
        # linear combinations, rounded outward).
        J_lo, J_hi = _point_combination(self.P, g_lo, g_hi)
        H_lo = H_hi = None
        if second:
            full = _triangle(p)[2]
            H_lo, H_hi = _point_combination(self.P, h_tri[0][:, full], h_tri[1][:, full])
        hit = (args, (J_lo, J_hi), (H_lo, H_hi) if second else None)
        self._cache = {key: hit}  # keeps args alive, so their ids stay unique
        return hit

    def _numpy_duals(self, duals: list, second: bool):
        """The output duals' gradients and Hessian triangles as stacked arrays (zero where a
        dual has none): ``g_lo, g_hi`` (n, p, K) and, with ``second``, ``(h_lo, h_hi)``
        (n, p (p + 1) / 2, K) (else None)."""
        K = duals[0].v.lo.shape[0]
        p = self.n + self.d
        zero_g, zero_H = np.zeros((p, K)), np.zeros((p * (p + 1) // 2, K))
        g_lo = np.stack([zero_g if u.g is None else u.g.lo for u in duals])
        g_hi = np.stack([zero_g if u.g is None else u.g.hi for u in duals])
        if not second:
            return g_lo, g_hi, None
        h_lo = np.stack([zero_H if u.H is None else u.H.lo for u in duals])
        h_hi = np.stack([zero_H if u.H is None else u.H.hi for u in duals])
        return g_lo, g_hi, (h_lo, h_hi)

    def jac_ew_interval(self, *args, second: bool = True):
        # Over a tube, _tube_bounds asks for the Hessian next with the same arguments.
        J_lo, J_hi = self._cached(args, second)[1]
        return [[_iv(J_lo[i, j], J_hi[i, j]) for j in range(J_lo.shape[1])] for i in range(self.n)]

    def hessian_bounds(self, *args) -> tuple[np.ndarray, np.ndarray]:
        """``(H_lo, H_hi)``, each (n, n + d, n + d, K): the interval Hessian of F over the
        box ``args`` (as :meth:`hessian_interval`, as arrays)."""
        return self._cached(args, True)[2]

    def jacobian_hessian_bounds(self, *args):
        """``(J_lo, J_hi, H_lo, H_hi)``: :meth:`jac_ew_interval` and :meth:`hessian_interval`
        over the box ``args`` as arrays (n, n + d, K) and (n, n + d, n + d, K)."""
        _, (J_lo, J_hi), (H_lo, H_hi) = self._cached(args, True)
        return J_lo, J_hi, H_lo, H_hi

    def hessian_interval(self, *args):
        H_lo, H_hi = self._cached(args, True)[2]
        p = H_lo.shape[1]
        return [
            [[_iv(H_lo[i, a, b], H_hi[i, a, b]) for b in range(p)] for a in range(p)]
            for i in range(self.n)
        ]

    def jac_ew_point(self, *args):
        from drake_funnels.funnels.interval_arithmetic import Interval

        lifted = [Interval.lift(np.asarray(a, dtype=float)) for a in args]
        J_lo, J_hi = self._cached(lifted, False)[1]
        mid = 0.5 * (J_lo + J_hi)
        return [[mid[i, j] for j in range(mid.shape[1])] for i in range(self.n)]

    def f_natural_interval(self, *args):
        """F over the box by the mean-value form about e = w = 0, where F(0, 0, rho(t)) = 0:
        ``F in J(hull(E, 0), W, R) (E, W)``."""
        from drake_funnels.funnels.interval_arithmetic import Interval, interval_matvec

        n, d = self.n, self.d
        ew = [Interval.lift(a) for a in args[: n + d]]
        if all(np.all(c.lo <= 0) and np.all(c.hi >= 0) for c in ew):
            J_lo, J_hi = self._cached(args, False)[1]
        else:
            hulled = [c.hull(0.0) for c in ew] + list(args[n + d :])
            J_lo, J_hi = self._cached(hulled, False)[1]
        K = J_lo.shape[-1]
        vec = _iv(
            np.stack([np.broadcast_to(c.lo, (K,)) for c in ew], axis=1),
            np.stack([np.broadcast_to(c.hi, (K,)) for c in ew], axis=1),
        )
        out = interval_matvec(np.moveaxis(J_lo, -1, 0), np.moveaxis(J_hi, -1, 0), vec)
        return [_iv(out.lo[:, i], out.hi[:, i]) for i in range(n)]

    def zero_interval(self, *args):
        """d F(0, 0, rho) / d rho along the reference: F(0, 0, rho(t)) = 0 identically."""
        return [[0.0] * (2 * self.k) for _ in range(self.n)]

    def zero_point(self, *args):
        return [0.0] * self.n

    # -- second-order Taylor models of the remainder --------------------------------------
    def _depends_on_error(self) -> list:
        """Per node: whether it depends on e or w (else on the reference only)."""
        dep = []
        for op in self.ops:
            if op[0] == "input":
                dep.append(op[1] in ("e", "w"))
            elif op[0] in ("const", "rational"):
                dep.append(False)
            elif op[0] == "pow":
                dep.append(dep[op[1]])
            else:
                dep.append(any(dep[a] for a in op[1]))
        return dep

    def _taylor_models(self, e_models, w_models, r_models, shared=None) -> list:
        """Every node as a Taylor model, for inputs given as Taylor models (``e_models``: the
        state error in state coordinates). ``shared(t)``: the model of reference-only node t
        (evaluated once for all steps) instead of evaluating it again."""
        from drake_funnels.funnels import taylor_model as tm
        from drake_funnels.funnels.interval_arithmetic import Interval

        cols = {"e": e_models, "w": w_models, "r": r_models}
        m_q = e_models[0].m_q
        lift = [None] * len(self.ops)
        dep = self.depends_on_error
        for t, op in enumerate(self.ops):
            kind = op[0]
            if shared is not None and not dep[t]:
                lift[t] = shared(t)
            elif kind == "input":
                lift[t] = cols[op[1]][op[2]]
            elif kind == "const":
                lift[t] = tm.TaylorModel.constant(Interval(float(op[1])), m_q)
            elif kind == "rational":
                lift[t] = tm.TaylorModel.constant(Interval(float(op[1])) / float(op[2]), m_q)
            elif kind in ("add", "mul"):
                # reference-only factors first: their products carry no quadratic terms
                args = sorted((lift[a] for a in op[1]), key=lambda u: u.xi)
                out = args[0]
                for a in args[1:]:
                    out = out + a if kind == "add" else out * a
                lift[t] = out
            elif kind == "pow":
                lift[t] = tm.tm_power(lift[op[1]], op[2], op[3])
            elif kind == "sin":
                lift[t] = tm.tm_sin(lift[op[1][0]])
            elif kind == "cos":
                lift[t] = tm.tm_cos(lift[op[1][0]])
            elif kind == "atan2":
                lift[t] = tm.tm_atan2(*(lift[a] for a in op[1]))
        return lift

    def _taylor_program(self):
        """The Taylor models of :meth:`remainder_model` as a ``funnels.taylor_kernel``
        program (cached for the current ``P``): the error-dependent nodes (the operations of
        :meth:`_taylor_models`: an n-ary addition or product as a chain, reference-only
        factors first; integer powers as products, as ``tm_power``), then the outputs'
        differences from their values at zero error in tape coordinates, ``P (F(z, rho) -
        F(0, rho))`` (``linear_combination``'s operations). Returns a dict: ``program`` (K, 6),
        ``constants`` (the SCALE factors), ``rows`` (store rows: node t in row t, then the
        rest), ``e_rows``/``w_rows`` (the inputs' rows), ``zero_rows`` (the outputs at zero
        error, loaded with the reference-only nodes), ``y_rows`` (the result, n rows)."""
        key = self.P.tobytes()
        cached = getattr(self, "_program", None)
        if cached is not None and cached["key"] == key:
            return cached
        from drake_funnels.funnels import taylor_kernel as tk

        dep = self.depends_on_error
        program, constants = [], []
        rows = len(self.ops)

        def new_row():
            nonlocal rows
            rows += 1
            return rows - 1

        def chain(opcode, t, args):
            acc = args[0]
            for j, a in enumerate(args[1:]):
                dst = t if j == len(args) - 2 else new_row()
                program.append((opcode, dst, acc, a, 0, 1))
                acc = dst

        def scale(a, factor):
            dst = new_row()
            program.append((tk.SCALE, dst, a, -1, len(constants), 1))
            constants.append(float(factor))
            return dst

        e_rows, w_rows = np.zeros(self.n, dtype=np.int64), np.zeros(self.d, dtype=np.int64)
        for t, op in enumerate(self.ops):
            kind = op[0]
            if kind == "input" and op[1] in ("e", "w"):
                (e_rows if op[1] == "e" else w_rows)[op[2]] = t
            if not dep[t] or kind == "input":
                continue
            if kind in ("add", "mul"):
                args = sorted(op[1], key=lambda a: dep[a])  # stable, as _taylor_models' sort
                chain(tk.ADD if kind == "add" else tk.MUL, t, args)
            elif kind == "pow" and op[3] == 1 and op[2] >= 2:
                chain(tk.MUL, t, [op[1]] * op[2])
            elif kind == "pow":
                program.append((tk.POW, t, op[1], -1, op[2], op[3]))
            elif kind in ("sin", "cos"):
                program.append((tk.SIN if kind == "sin" else tk.COS, t, op[1][0], -1, 0, 1))
            else:
                raise NotImplementedError(f"{kind} of the error state in the Taylor models")
        zero_rows = np.array([new_row() for _ in self.outputs], dtype=np.int64)
        diff = []
        for o, z in zip(self.outputs, zero_rows, strict=True):
            dst = new_row()
            program.append((tk.ADD, dst, o, scale(z, -1.0), 0, 1))
            diff.append(dst)
        y_rows = []
        for P_row in self.P:
            acc = None
            for coefficient, a in zip(P_row, diff, strict=True):
                if coefficient == 0.0:
                    continue
                term = scale(a, coefficient)
                if acc is None:
                    acc = term
                else:
                    dst = new_row()
                    program.append((tk.ADD, dst, acc, term, 0, 1))
                    acc = dst
            y_rows.append(acc)
        self._program = {
            "key": key,
            "program": np.array(program, dtype=np.int64).reshape(-1, 6),
            "constants": np.array(constants),
            "rows": rows,
            "e_rows": e_rows,
            "w_rows": w_rows,
            "zero_rows": zero_rows,
            "y_rows": np.array(y_rows, dtype=np.int64),
        }
        return self._program

    def _shared_loader(self, nodes, num_steps: int, m: int, m_q: int, timed: bool):
        """``load(store, i)``: writes step i's Taylor models of the reference-only nodes the
        program reads, and of the outputs at zero error (from ``nodes``, every node's model
        over all steps at zero error), into ``store``; ``load.store`` is a ``ModelStore`` for
        the program."""
        from drake_funnels.funnels import taylor_kernel as tk

        compiled = self._taylor_program()
        dep = self.depends_on_error
        read = set()
        for t, op in enumerate(self.ops):
            if dep[t] and op[0] in ("add", "mul", "sin", "cos", "atan2"):
                read.update(a for a in op[1] if not dep[a])
        sources = sorted(read) + list(self.outputs)
        rows = np.array(sorted(read) + list(compiled["zero_rows"]), dtype=np.int64)
        scalars = np.zeros((num_steps, len(rows), tk.NUM_COLUMNS))
        linear = np.zeros((num_steps, len(rows), m))
        for j, t in enumerate(sources):
            u = nodes[t]
            if u.xi or u.Q is not None or u.T is not None:
                raise ValueError(f"node {t} at zero error has error terms")
            scalars[:, j, tk.C] = u.c
            scalars[:, j, tk.LO], scalars[:, j, tk.HI] = u.lo, u.hi
            if u.S is not None:
                scalars[:, j, tk.S] = u.S
            if u.l is not None:
                linear[:, j, :] = np.broadcast_to(u.l, (m, num_steps)).T

        def load(store, i: int) -> None:
            store.scalars[rows] = scalars[i]
            store.l[rows] = linear[i]
            store.restat(rows)

        load.store = tk.ModelStore(compiled["rows"], m, m_q, timed)
        return load

    def _compiled_remainder_bound(self, store, load_step, M, y_mid, y_rad, e_err, linear):
        """:meth:`remainder_model`'s bound for one step with the compiled program: the inputs
        ``e = M (y_mid + y_rad xi) + [-e_err, e_err]``, ``w_j = y_mid + y_rad xi`` written
        into ``store`` (``load_step`` loads the rest), the program run, then ``linear`` (the
        linearisation's terms and their rounding, see ``bound_over_box``) subtracted from the
        outputs, which are bounded."""
        from drake_funnels.funnels import taylor_kernel as tk
        from drake_funnels.funnels import taylor_model as tm

        n, d = self.n, self.d
        p = n + d
        compiled = self._taylor_program()
        load_step(store)
        eps = np.finfo(float).eps
        e_rows, w_rows, y_rows = compiled["e_rows"], compiled["w_rows"], compiled["y_rows"]
        s = store.scalars
        store.l[e_rows] = 0.0
        store.l[e_rows, :n] = M * y_rad[None, :n]
        s[e_rows] = 0.0
        s[e_rows, tk.C] = M @ y_mid[:n]
        err = e_err + (n + 2) * eps * (np.abs(M) @ (np.abs(y_mid[:n]) + y_rad[:n]))
        err = tm._up(err)
        s[e_rows, tk.LO], s[e_rows, tk.HI] = -err, err
        store.l[w_rows] = 0.0
        store.l[w_rows, n + np.arange(d)] = y_rad[n:]
        s[w_rows] = 0.0
        s[w_rows, tk.C] = y_mid[n:]
        s[e_rows, tk.XI] = s[w_rows, tk.XI] = 1.0
        store.restat(np.concatenate([e_rows, w_rows]))
        store.run(compiled["program"], compiled["constants"])
        # Subtract (AB + tau AB_time) z = L y + tau L_t y, z = Tf y, y = y_mid + y_rad xi.
        L, lin_c, lin_err, L_t, lin_t = linear
        l = store.l[y_rows]
        err = lin_err + tm._up(
            4 * eps * (np.abs(L) @ y_rad + np.abs(lin_c) + np.abs(l[:, :p]).sum(axis=1))
        )
        l[:, :p] -= L * y_rad[None, :]
        if store.timed:
            T = store.T[y_rows]
            old_t = np.abs(l[:, p]) + np.abs(T).sum(axis=1)
            l[:, p] -= lin_t
            store.T[y_rows] = T - L_t * y_rad[None, :]
            err = tm._up(err + 4 * eps * (np.abs(L_t) @ y_rad + np.abs(lin_t) + old_t))
        store.l[y_rows] = l
        s[y_rows, tk.C] -= lin_c
        s[y_rows, tk.LO] -= err
        s[y_rows, tk.HI] += err
        store.restat(y_rows)
        return store.bounds(y_rows)

    def remainder_model(self, R, reference_in_time=None):
        """``rem(i, shape, AB, AB_time=None)``: an enclosure of the linearisation remainder
        ``F(z, rho) - AB z`` over step i's error set, for every reference ``rho`` in the
        step's enclosure ``R[i]`` ((num_steps, k) Interval), by second-order Taylor models in
        the set's shape coordinates (``shape`` from ``funnels.interval._shape_coordinates``;
        ``AB``: (n, n + d), tape coordinates). Uses ``F(z, rho) = f(x_nom(r) + e, w, r) -
        f(x_nom(r), 0, r)`` (``F(0, rho(t)) = 0`` along the reference), with ``rho`` as shared
        linear variables so that the reference's variation over the step cancels.

        With ``reference_in_time = (c, a, b)`` ((num_steps, k) arrays: over step i the
        reference is ``r(t) in c + a tau + [-b, b]``, ``tau`` in [-1, 1] the normalised time
        over the step) the reference is a model in ``tau``, products of the error with ``tau``
        are kept, and ``rem`` encloses ``F(z, rho(t)) - (AB + tau AB_time) z`` over the step
        (``AB_time``: (n, n + d), the linearisation's first-order change over half a step;
        ``funnels.interval``'s time-varying linearisation)."""
        from drake_funnels.funnels import taylor_model as tm
        from drake_funnels.funnels.interval_arithmetic import Interval

        n, d, k = self.n, self.d, self.k
        p = n + d
        m_q = p
        num_steps = R.lo.shape[0]
        timed = reference_in_time is not None
        m = p + k + int(timed)

        def reference_models(lo, hi):
            c = 0.5 * (lo + hi)
            rad = tm._up(np.maximum(hi - c, c - lo))
            models = []
            for j in range(k):
                l = np.zeros((m, c.shape[0]))
                l[p + j] = rad[:, j]
                zero = np.zeros(c.shape[0])
                models.append(tm.TaylorModel(c[:, j].copy(), l, None, zero, zero, m_q, False))
            return models

        def reference_models_in_time(c, a, b):
            models = []
            for j in range(k):
                l = np.zeros((m, c.shape[0]))
                l[p] = a[:, j]  # tau
                l[p + 1 + j] = b[:, j]  # the rest of the step's variation, one variable each
                zero = np.zeros(c.shape[0])
                models.append(
                    tm.TaylorModel(c[:, j].copy(), l, None, zero, zero, m_q, False, tau=True)
                )
            return models

        zero = np.zeros(num_steps)
        zero_model = tm.TaylorModel(zero, None, None, zero, zero, m_q, False, tau=timed)
        references = (
            reference_models_in_time(*reference_in_time) if timed else reference_models(R.lo, R.hi)
        )
        nodes = self._taylor_models([zero_model] * n, [zero_model] * d, references)

        def step_model(model, i):
            def take(x):  # the last axis is the step's (scalars broadcast); one step: scalar
                return x if x is None or np.ndim(x) == 0 else x[..., i]

            return tm.TaylorModel(
                take(model.c),
                take(model.l),
                take(model.Q),
                take(model.lo),
                take(model.hi),
                m_q,
                model.xi,
                take(model.T),
                model.tau,
                take(model.S),
            )

        eps = np.finfo(float).eps
        load = None
        if self.compiled_remainder:
            load = self._shared_loader(nodes, num_steps, m, m_q, timed)

        def remainder(i: int, shape, AB: np.ndarray, AB_time: np.ndarray | None = None):
            if (AB_time is not None) != timed:
                raise ValueError("AB_time goes with a remainder model made with reference_in_time")
            Tf, yz, delta, _ = shape
            lo, hi = bound_over_box(
                Tf,
                yz.lo,
                yz.hi,
                delta,
                AB,
                AB_time,
                lambda t: step_model(nodes[t], i),
                None if load is None else lambda store: load(store, i),
            )
            return Interval(lo, hi)

        def remainder_steps(steps, Tf, y_lo, y_hi, delta, AB, AB_time=None):
            """``remainder`` for several steps at once (vectorised over them, one shape
            matrix ``Tf``): ``y_lo, y_hi, delta`` (len(steps), n + d) the boxes and residual
            bounds of their sets in ``Tf``'s coordinates, ``AB``/``AB_time`` (len(steps), n,
            n + d). Returns an Interval (len(steps), n)."""
            if (AB_time is not None) != timed:
                raise ValueError("AB_time goes with a remainder model made with reference_in_time")
            steps = np.asarray(steps)
            lo, hi = bound_over_box(
                Tf,
                y_lo.T,
                y_hi.T,
                delta.T,
                np.moveaxis(AB, 0, -1),
                None if AB_time is None else np.moveaxis(AB_time, 0, -1),
                lambda t: step_model(nodes[t], steps),
            )
            return Interval(lo.T, hi.T)

        def bound_over_box(Tf, yz_lo, yz_hi, delta, AB, AB_time, shared, load_step=None):
            """The enclosure over ``{Tf y + delta}``, y in [yz_lo, yz_hi]: arrays (p,) for one
            step (scalar models) or (p, L) for L steps, ``AB`` (n, p) or (n, p, L). With
            ``load_step`` (one step: loads the reference-only nodes into a ``ModelStore``) the
            error-dependent nodes run as a compiled program (:meth:`_compiled_remainder_bound`)."""
            K = yz_lo.shape[1:]

            def col(v):  # a vector against arrays whose last axis is the steps'
                return v.reshape(v.shape + (1,) * len(K))

            # products with the steps' axis last (one step: the plain products, to the bit)
            if K:

                def mat_vec(A, v):  # (n, p, L) (p, L) -> (n, L)
                    return np.einsum("np...,p...->n...", A, v)

                def mat_mat(A, B):  # (n, p, L) (p, q) -> (n, q, L)
                    return np.einsum("np...,pq->nq...", A, B)

                def dot(a, b):  # (p, L) (p, L) -> (L,)
                    return (a * b).sum(axis=0)

            else:

                def mat_vec(A, v):
                    return A @ v

                def mat_mat(A, B):
                    return A @ B

                def dot(a, b):
                    return a @ b

            # The set lies in {Tf y + delta}; absorb delta into the box of y rigorously.
            X_T, dT = tm.inverse_enclosure(Tf)
            spill = tm._up((np.abs(X_T) + dT) @ delta)
            y_lo, y_hi = yz_lo - spill, yz_hi + spill
            y_mid = 0.5 * (y_lo + y_hi)
            y_rad = tm._up(np.maximum(y_hi - y_mid, y_mid - y_lo))
            # State error e = X q (X: the float inverse of P, |P^-1 - X| <= Q_delta),
            # q = T y: e = M y with M = X T (errors into the remainder).
            T = Tf[:n, :n]
            M = self.X @ T
            q_mag = np.abs(T) @ (np.abs(y_mid[:n]) + y_rad[:n])
            e_err = tm._up(
                self.Q_delta * q_mag.sum(axis=0)
                + (n + 2) * eps * (np.abs(self.X) @ q_mag + np.abs(M) @ np.abs(y_mid[:n]))
            )
            # Subtract (AB + tau AB_time) z = L y + tau L_t y, z = Tf y, y = y_mid + y_rad xi.
            L = mat_mat(AB, Tf)
            lin_c = mat_vec(L, y_mid)
            y_mag = np.abs(Tf) @ (np.abs(y_mid) + y_rad)
            lin_err = tm._up((p + 2) * eps * mat_vec(np.abs(AB), y_mag))
            L_t = lin_t = None
            if timed:
                L_t = mat_mat(AB_time, Tf)
                lin_t = mat_vec(L_t, y_mid)
                lin_err = tm._up(lin_err + (p + 2) * eps * mat_vec(np.abs(AB_time), y_mag))
            if load_step is not None:
                return self._compiled_remainder_bound(
                    load.store, load_step, M, y_mid, y_rad, e_err, (L, lin_c, lin_err, L_t, lin_t)
                )
            # Scalar models for one step (``TaylorModel`` without the K axis).
            e_models, w_models = [], []
            for a in range(n):
                l = np.zeros((m, *K))
                l[:n] = col(M[a]) * y_rad[:n]
                c = M[a] @ y_mid[:n]
                err = e_err[a] + (n + 2) * eps * (np.abs(M[a]) @ (np.abs(y_mid[:n]) + y_rad[:n]))
                err = tm._up(err)
                e_models.append(tm.TaylorModel(c, l, None, -err, err, m_q, True, tau=timed))
            for j in range(d):
                l = np.zeros((m, *K))
                l[n + j] = y_rad[n + j]
                zero = np.zeros(K)[()]
                w_models.append(
                    tm.TaylorModel(y_mid[n + j], l, None, zero, zero, m_q, True, tau=timed)
                )
            # the reference enters only through reference-only nodes, all shared
            lift = self._taylor_models(e_models, w_models, None, shared=shared)
            at_z = [lift[o] for o in self.outputs]
            diff = [a + shared(o).scale(-1.0) for a, o in zip(at_z, self.outputs, strict=True)]
            rows = tm.linear_combination(self.P, diff, m_q)  # tape coordinates y' = P e'
            lo, hi = np.empty((n, *K)), np.empty((n, *K))
            for a, row in enumerate(rows):
                l = np.zeros((m, *K)) if row.l is None else row.l.copy()
                # rounding of the products and of the differences (relative to both terms)
                err = lin_err[a] + tm._up(
                    4 * eps * (dot(np.abs(L[a]), y_rad) + abs(lin_c[a]) + np.abs(l[:p]).sum(axis=0))
                )
                l[:p] -= L[a] * y_rad
                T_row = row.T
                if timed:
                    old_t = abs(l[p]) + (0.0 if T_row is None else np.abs(T_row).sum(axis=0))
                    l[p] -= lin_t[a]
                    T_row = -L_t[a] * y_rad if T_row is None else T_row - L_t[a] * y_rad
                    err = tm._up(
                        err + 4 * eps * (dot(np.abs(L_t[a]), y_rad) + abs(lin_t[a]) + old_t)
                    )
                out = tm.TaylorModel(
                    row.c - lin_c[a],
                    l,
                    row.Q,
                    row.lo - err,
                    row.hi + err,
                    m_q,
                    True,
                    T_row,
                    timed,
                    row.S,
                ).bound()
                lo[a], hi[a] = out.lo, out.hi
            return lo, hi

        remainder.steps = remainder_steps
        return remainder

    def error_dynamics(self):
        from drake_funnels.funnels.interval import ErrorDynamics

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


#: Time step of the drone's interval funnels [s] (dyadic).
FUNNEL_STEP = 1.0 / 256.0

#: Reference (20) of straight, level flight at 1 m/s along +y: where the error coordinates'
#: linear change of variables is designed (``error_transform``).
_CRUISE_REFERENCE = np.zeros(20)
_CRUISE_REFERENCE[5] = 1.0


def error_transform(tape, params: DroneParams | None = None, rate_coordinates: bool = False):
    """The linear change of error coordinates ``y = P e`` of the drone's interval funnels.

    In state-error coordinates the reachable set is a thin, strongly correlated sliver (the
    attitude follows the tilt the position loop asks for, the velocity error follows the
    position error), so every box-shaped bound of the method (a-priori tube, Hessian over
    the tube, quadratic remainder over a box) is far wider than the set. ``P`` names the
    controller's own error variables, from the closed loop linearised in cruise:

    * ``y_p = e_p`` (position: unchanged, so the position bounds come back exactly);
    * ``y_v = e_v + (K_p / K_v) e_p`` (the commanded-force error ``K_p e_p + K_v e_v``);
    * ``y_rpy = e_rpy + A_wr^-1 (A_wp e_p + A_wv e_v)``: the attitude error relative to the
      attitude the position loop commands (A_wr, A_wp, A_wv: the angular-acceleration rows of
      the linearisation), which the attitude loop keeps small;
    * ``y_rate = e_rate`` (or, with ``rate_coordinates``, plus ``wR / (2 zeta_R) y_rpy``),

    then balanced by powers of two (``scipy.linalg.matrix_balance`` of the linearisation in
    ``y``). The change of variables is an exact identity on the ODE (``P^-1`` is enclosed
    rigorously, see ``_Tape.set_transform``); only the shape of the sets changes.
    """
    from scipy.linalg import matrix_balance

    params = params if params is not None else DroneParams()
    A = cruise_linearisation(params)
    P = _controller_rows(A, params, rate_coordinates)
    A_y = P @ A @ np.linalg.inv(P)
    _, (scale, _) = matrix_balance(np.abs(A_y), permute=False, separate=True)
    P = P / scale[:, None]  # y_scaled = D^-1 y; D powers of two
    tape.set_transform(P)
    return P


def _controller_rows(A: np.ndarray, params: DroneParams, rate_coordinates: bool) -> np.ndarray:
    """The rows of :func:`error_transform` (before balancing) from the cruise Jacobian A."""
    K_p, K_v, _, _ = params.gains.matrices(params.quadrotor)
    P = np.eye(NUM_STATES)
    p, rpy, v, rate = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
    P[v, p] = np.diag(K_p / K_v)
    A_wr = A[rate, rpy]
    P[rpy, p] = np.linalg.solve(A_wr, A[rate, p])
    P[rpy, v] = np.linalg.solve(A_wr, A[rate, v])
    if rate_coordinates:
        g = params.gains
        P[rate] += g.attitude_frequency / (2 * g.attitude_damping) * P[rpy]
    P[np.abs(P) < 1e-12] = 0.0
    return P


def cruise_linearisation(params: DroneParams | None = None) -> np.ndarray:
    """``A = df/dx`` (12 x 12) of the closed loop in straight, level cruise (1 m/s along +y,
    ``w = 0``): Drake's ``FirstOrderTaylorApproximation`` of ``closed_loop(...,
    reference_as_input=True)`` with the reference held at that cruise."""
    from pydrake.systems.primitives import FirstOrderTaylorApproximation

    params = params if params is not None else DroneParams()
    diagram = closed_loop(primitive_library(params)[0], params, reference_as_input=True)
    context = diagram.CreateDefaultContext()
    g = params.quadrotor.gravity
    context.SetContinuousState(nominal_state_from_reference(list(_CRUISE_REFERENCE), g))
    diagram.GetInputPort("r").FixValue(context, _CRUISE_REFERENCE)
    diagram.GetInputPort("w").FixValue(context, np.zeros(NUM_DISTURBANCES))
    linear = FirstOrderTaylorApproximation(
        diagram,
        context,
        input_port_index=diagram.GetInputPort("w").get_index(),
        output_port_index=diagram.GetOutputPort("x").get_index(),
    )
    return np.array(linear.A())


def inlet_shape(params: DroneParams | None = None) -> np.ndarray:
    """The matrix ``M`` of the library's common inlet ``{lo <= M x <= hi}``: the controller's
    error variables of :func:`error_transform` (rows 0-2 position; 3-5 attitude relative to the
    attitude the position loop commands; 6-8 the commanded-force error, position plus
    ``2 zeta_p / wp`` = 0.4 s times velocity; 9-11 rpy rates), each row scaled to unit
    max-norm, from :func:`cruise_linearisation`.

    Why not a box: the reachable set is a correlated sliver, and its axis-aligned box holds
    states no trajectory reaches (a tilt the position loop does not ask for, with a position
    error that asks for the opposite), from which the stiff attitude loop swings the rates to
    ~1.8 rad/s within the first steps; that transient's nonlinearity is what the funnels then
    carry. From this shape the rates stay under 0.85 rad/s at 75 % of the box; on "x+0.6" at
    60 % the funnel from the inlet's bounding box has 1.64-1.77x wider position boxes, at 75 %
    it is undefined (``tools/bench_drone_funnel.py --box-baseline [--fraction 0.6]``)."""
    params = params if params is not None else DroneParams()
    M = _controller_rows(cruise_linearisation(params), params, rate_coordinates=False)
    return M / np.abs(M).max(axis=1, keepdims=True)


#: Diagonal error scaling (per position, rpy, velocity, rpy rate; powers of two) of the
#: ``coordinates="diagonal"`` option of :func:`interval_error_dynamics`.
STATE_SCALE = 2.0 ** np.repeat([0.0, -4.0, -2.0, -8.0], 3)


def interval_error_dynamics(
    params: DroneParams | None = None,
    rate_coordinates: bool = False,
    coordinates: str = "controller",
):
    """The drone's error dynamics for the interval method: a ``_Tape`` (its
    ``error_dynamics()`` is the ``ErrorDynamics`` of ``funnels.interval``) in the coordinates
    of :func:`error_transform`. Built once (about 10 s) and shared by all seven primitives."""
    from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

    params = params if params is not None else DroneParams()
    primitive = primitive_library(params)[0]
    dynamics = ClosedLoopDynamics.from_diagram(
        closed_loop(primitive, params, reference_as_input=True)
    )
    g = params.quadrotor.gravity
    tape = _Tape(dynamics, lambda r: nominal_state_from_reference(r, g))
    if coordinates == "controller":
        error_transform(tape, params, rate_coordinates)
    elif coordinates == "diagonal":
        tape.set_transform(np.diag(STATE_SCALE))
    else:
        raise ValueError(f"coordinates must be 'controller' or 'diagonal', got {coordinates!r}")
    tape.ed = tape.error_dynamics()
    return tape


def compute_interval_funnel(
    primitive: MotionPrimitive,
    inlet,
    tape=None,
    outlet_shape: np.ndarray | None = None,
    step: float = FUNNEL_STEP,
    taylor_order: int = 12,
    disturbance_bound: np.ndarray = DISTURBANCE_BOUND,
    **config,
):
    """The interval funnel of one drone primitive from ``inlet`` (Box or Parallelotope, state
    coordinates, primitive-local frame) under ``|w| <= disturbance_bound``.

    ``funnels.interval.compute_interval_funnel`` runs in the coordinates ``y = P x`` of
    :func:`error_transform` (``tape`` from :func:`interval_error_dynamics`; ``config``:
    further ``IntervalFunnelConfig`` fields); its error sets are mapped back with the rigorous
    enclosure ``Q`` of ``P^-1``: the state box over step k is ``x_nom(R_k) + Q E_k`` (E_k the
    error box in y, R_k the reference enclosure over the step), the outlet zonotope
    ``X Z + box(|Q - X| |Z| + rounding)``, and the outlet parallelotope its support bounds in
    ``outlet_shape`` (default the inlet's M).
    """
    from drake_funnels.funnels import interval
    from drake_funnels.funnels.funnel import Funnel
    from drake_funnels.funnels.interval_arithmetic import Interval, interval_matvec
    from drake_funnels.funnels.reference_enclosure import enclose_reference
    from drake_funnels.funnels.sets import Box, Parallelotope, Zonotope

    if isinstance(inlet, Box):
        inlet = Parallelotope.from_box(inlet)
    if not isinstance(inlet, Parallelotope):
        raise TypeError(f"the drone's inlet must be a Box or Parallelotope, got {inlet!r}")
    if inlet.dim != NUM_STATES:
        raise ValueError(f"inlet has {inlet.dim} dimensions, the drone has {NUM_STATES}")
    if tape is None:
        tape = interval_error_dynamics()
    check_nominal_follows_reference(primitive, tape.nominal_map)
    n, eps = NUM_STATES, np.finfo(float).eps
    P, X = tape.P, tape.X
    shape = inlet.M if outlet_shape is None else np.asarray(outlet_shape, dtype=float)
    # Inlet in y = P x: {lo <= M x <= hi} = {lo <= M X y - M (X P - I) x <= hi}.
    lo_x, hi_x = inlet.bounding_box()
    x_mag = np.maximum(np.abs(lo_x), np.abs(hi_x))
    XP_err = np.abs(X @ P - np.eye(n)) + (n + 2) * eps * (np.abs(X) @ np.abs(P) + np.eye(n))
    M_y = inlet.M @ X
    inflate = np.abs(inlet.M) @ (XP_err @ x_mag) * (1 + 8 * eps)
    inflate += (n + 2) * eps * (np.abs(inlet.M) @ np.abs(X) @ (np.abs(P) @ x_mag)) + 1e-300
    y_inlet = Parallelotope(
        M_y, np.nextafter(inlet.lo - inflate, -np.inf), np.nextafter(inlet.hi + inflate, np.inf)
    )
    # No prediction pass: with wR = 60 the (unvalidated) prediction predicts tubes over which
    # the dynamics are undefined on most primitives, and where it holds it is slower. Tubes
    # guessed 32 steps at a time (``IntervalFunnelConfig.lookahead``; a step that falls short
    # grows the rest of its window too): fewer tube evaluations than 8, none fewer with 64.
    # Timings of both: docs/performance.md, 'The drone's interval funnel: where the time goes'.
    settings = {
        "step": step,
        "taylor_order": taylor_order,
        "prediction_passes": 0,
        "lookahead": 32,
    } | config

    def attempt(settings: dict):
        return interval.compute_interval_funnel(
            primitive,
            None,
            None,
            y_inlet,
            disturbance_bound,
            interval.IntervalFunnelConfig(**settings),
            error_dynamics=tape.ed,
            outlet_shape=M_y,
        )

    try:
        result = attempt(settings)
    except interval.FunnelBlowUpError:
        if settings["prediction_passes"] == 0:
            raise
        # The vectorised prediction passes can predict tubes over which the dynamics are
        # undefined; growing every tube from the last validated step instead is slower, and
        # gives the same guarantee.
        result = attempt(settings | {"prediction_passes": 0})
    arrays = dict(result.arrays)
    Q = tape.Q

    def to_state_error(lo, hi):
        e = interval_matvec(Q.lo, Q.hi, Interval(lo, hi))
        return e.lo, e.hi

    # State boxes: x_nom(R_k) + Q E_k, the nominal in state coordinates over each step.
    times = result.times
    order = primitive.reference_derivative_order
    k = tape.k
    R = enclose_reference(primitive.reference_trajectory, order + 1, times[:-1], times[1:])[:, :k]
    xn = tape.nominal_state_interval(*[R[:, j] for j in range(k)])
    xn_lo = np.stack([np.broadcast_to(v.lo, (len(times) - 1,)) for v in xn], axis=1)
    xn_hi = np.stack([np.broadcast_to(v.hi, (len(times) - 1,)) for v in xn], axis=1)
    e_lo, e_hi = to_state_error(arrays["error_lo"], arrays["error_hi"])
    state = Interval(xn_lo, xn_hi) + Interval(e_lo, e_hi)
    arrays["error_lo"], arrays["error_hi"] = e_lo, e_hi
    arrays["point_error_lo"], arrays["point_error_hi"] = to_state_error(
        arrays["point_error_lo"], arrays["point_error_hi"]
    )
    # Outlet zonotope back in x: X c + X G beta + box(delta (|c| + |G| 1) + rounding).
    c_y, G_y = arrays["outlet_center"], arrays["outlet_generators"]
    mag = np.abs(c_y) + np.abs(G_y).sum(axis=1)
    c_x, G_x = X @ c_y, X @ G_y
    box = tape.Q_delta * mag.sum() + (G_y.shape[1] + n + 4) * eps * (np.abs(X) @ mag)
    box = box * (1 + 8 * eps) + 1e-300
    G_x = np.hstack([G_x, np.diag(box)])
    arrays["outlet_center"], arrays["outlet_generators"] = c_x, G_x
    arrays["transform"] = P
    out_lo, out_hi = Zonotope(c_x, G_x).support_bounds(shape)
    return Funnel(
        primitive=result.primitive,
        times=times,
        interval_lo=state.lo,
        interval_hi=state.hi,
        nominal=result.nominal,
        inlet=inlet,
        outlet=Parallelotope(shape, out_lo, out_hi),
        method=result.method,
        soundness=result.soundness
        + " Drone: computed in linear error coordinates y = P x (drone.error_transform), P^-1 "
        "enclosed rigorously and every set mapped back with that enclosure; F(0, 0, rho(t)) = "
        "0 by the flatness feed-forward (drone.nominal_state_from_reference).",
        disturbance_bound=result.disturbance_bound,
        metadata=result.metadata,
        arrays=arrays,
    )


#: Fraction of :data:`DISTURBANCE_BOUND` (0.08 m/s^2, 0.02 N m per axis) at which the seven
#: default turns validate and compose, with the default gains, step :data:`LIBRARY_STEP` and the
#: inlet of :func:`inlet_shape` (the frontier and the probes behind it: docs/results.md, 'The
#: drone's disturbance fraction').
FUNNEL_DISTURBANCE_FRACTION = 0.8

#: Seven gentler primitives (lateral end offsets -0.24 ... 0.24 m, 0.08 m apart; peak lateral
#: acceleration 2.2 m/s^2) whose funnels compose at the paper's whole disturbance box:
#: ``funnel_library(params=DroneParams(primitives=WHOLE_BOX_PRIMITIVES),
#: disturbance_fraction=1.0)``; 0.24 m is below the sharpest turn that composes there
#: (docs/results.md, 'The drone's disturbance fraction').
WHOLE_BOX_PRIMITIVES = DronePrimitiveConfig(
    lateral_offsets=(-0.24, -0.16, -0.08, 0.0, 0.08, 0.16, 0.24)
)

#: Time step of the drone's funnel library [s] (dyadic; at 1/512 s the default library is
#: undefined at FUNNEL_DISTURBANCE_FRACTION: docs/performance.md, 'The step').
LIBRARY_STEP = 1.0 / 1024.0

#: First guess of the common inlet's half widths at INLET_GUESS_FRACTION of the box, in the
#: coordinates ``M x`` of :func:`inlet_shape` (rows: position [m]; attitude relative to the
#: commanded attitude, each row scaled to unit max-norm: roll and pitch rows in m, yaw in rad;
#: position + 0.4 s times velocity [m]; rpy rate [rad/s]); scaled with the fraction
#: (:func:`inlet_guess`). The fixed point of "x+0.6" composed with itself at 0.75 with the
#: variation of ``e^{A (h - s)}`` bounded at the step's ends, grown 3 %; scaled to 0.8, it holds
#: the default library's outlets (docs/results.md, 'The drone's disturbance fraction').
INITIAL_INLET_HALF_WIDTHS = np.array(
    [0.0062, 0.0071, 0.0053, 0.0062, 0.0053, 0.0031, 0.0084, 0.0091, 0.0057, 0.552, 0.461, 0.1335]
)
#: The disturbance fraction INITIAL_INLET_HALF_WIDTHS was measured at.
INLET_GUESS_FRACTION = 0.75


def inlet_guess(disturbance_fraction: float = FUNNEL_DISTURBANCE_FRACTION) -> np.ndarray:
    """The library's first inlet guess: half widths in the coordinates ``M x`` of
    :func:`inlet_shape` for a disturbance box of ``disturbance_fraction`` of the paper's
    (INITIAL_INLET_HALF_WIDTHS scaled linearly)."""
    fraction = float(disturbance_fraction)
    if not (np.isfinite(fraction) and 0 < fraction <= 1):
        raise ValueError(f"disturbance_fraction must lie in (0, 1], got {disturbance_fraction!r}")
    return INITIAL_INLET_HALF_WIDTHS * (fraction / INLET_GUESS_FRACTION)


def initial_inlet(
    params: DroneParams | None = None,
    disturbance_fraction: float = FUNNEL_DISTURBANCE_FRACTION,
    shape: np.ndarray | None = None,
):
    """The library's first inlet guess as a set: ``{|M (x - x0)| <= inlet_guess(fraction)}``,
    ``x0`` the primitives' common start state, ``M`` :func:`inlet_shape` (or ``shape``, to
    skip recomputing it)."""
    from drake_funnels.funnels.sets import Parallelotope

    params = params if params is not None else DroneParams()
    half_widths = inlet_guess(disturbance_fraction)
    M = inlet_shape(params) if shape is None else np.asarray(shape, dtype=float)
    if M.shape != (NUM_STATES, NUM_STATES):
        raise ValueError(f"shape must be a {NUM_STATES}x{NUM_STATES} matrix, got {M.shape}")
    center = M @ primitive_library(params)[0].nominal_state(0.0)
    return Parallelotope(M, center - half_widths, center + half_widths)


def funnel_library(
    method: str = "interval",
    params: DroneParams | None = None,
    cache_dir=None,
    progress: bool = False,
    step: float | None = None,
    disturbance_fraction: float = FUNNEL_DISTURBANCE_FRACTION,
    max_iterations: int = 4,
    workers: int = 1,
):
    """The drone's composable funnel library (``FunnelLibrary``), computed once and cached.

    ``method="interval"``: rigorous boxes (``funnels/interval.py`` through
    :func:`compute_interval_funnel`, diagonal power-of-two error scaling) for all seven
    primitives under the disturbance box ``disturbance_fraction * DISTURBANCE_BOUND`` (each
    funnel records the bound it holds for in ``funnel.disturbance_bound``). The common inlet
    is found by ``FunnelLibrary.compute``'s fixed point from :func:`initial_inlet` (a
    parallelotope in the controller's error coordinates, :func:`inlet_shape`), keeping its
    shape (``funnels.library.enclose_in_inlet_shape``). ``step`` overrides
    :data:`LIBRARY_STEP`. ``workers > 1``
    computes each iteration's seven funnels on that many forked processes (the same funnels,
    bit for bit; POSIX only).

    ``method="sos"`` raises ``NotImplementedError``: measured, the SOS method does not fit the
    drone (``tools/drone_sos_probe.py``: about 7 minutes per sample in the PSD cone, the SDSOS
    approximation misses the linearisation's invariance, the ellipsoidal shape alone ends
    3.7-5.6x the linearisation's reachable box).

    The cache key hashes the parameters, the bound, the step and the source of every module
    the funnels depend on (not the verifier, ``funnels/verify.py``, nor the SOS method,
    ``funnels/sos.py``); ``cache_dir`` defaults to
    ``$DRAKE_FUNNELS_CACHE`` or ``~/.cache/drake_funnels``; ``cache_dir=False`` skips it.
    """
    from drake_funnels.funnels.library import (
        FunnelLibrary,
        check_workers,
        enclose_in_inlet_shape,
    )

    if method == "sos":
        raise NotImplementedError("the drone's SOS funnels are not implemented")
    if method != "interval":
        raise ValueError(f"unknown funnel method {method!r}; available: 'interval'")
    params = params if params is not None else DroneParams()
    path, bound, step, _ = _library_settings(
        params, cache_dir, step, disturbance_fraction, max_iterations
    )
    check_workers(workers)
    if path is not None and (path / "library.json").exists():
        return FunnelLibrary.load(path)
    library = primitive_library(params)
    tape = interval_error_dynamics(params, coordinates="diagonal")

    def compute(primitive, inlet):
        return compute_interval_funnel(
            primitive, inlet, tape, outlet_shape=inlet.M, step=step, disturbance_bound=bound
        )

    result = FunnelLibrary.compute(
        library,
        compute,
        initial_inlet(params, disturbance_fraction),
        progress=progress,
        max_iterations=max_iterations,
        workers=workers,
        enclose=enclose_in_inlet_shape,
    )
    result.metadata |= {"disturbance_bound": bound.tolist(), "step": step}
    if path is not None:
        result.save(path)
    return result


def library_cache_path(
    params: DroneParams | None = None,
    cache_dir=None,
    step: float | None = None,
    disturbance_fraction: float = FUNNEL_DISTURBANCE_FRACTION,
    max_iterations: int = 4,
):
    """Where :func:`funnel_library` caches the library for these settings (None: no cache)."""
    params = params if params is not None else DroneParams()
    return _library_settings(params, cache_dir, step, disturbance_fraction, max_iterations)[0]


def _library_settings(params, cache_dir, step, disturbance_fraction, max_iterations):
    import os
    from pathlib import Path

    inlet_hw = inlet_guess(disturbance_fraction)
    step = LIBRARY_STEP if step is None else float(step)
    if not (np.isfinite(step) and step > 0):
        raise ValueError(f"step must be positive, got {step!r}")
    bound = float(disturbance_fraction) * DISTURBANCE_BOUND
    path = None
    if cache_dir is not False:
        key = _cache_key(
            "interval", params, (bound.tolist(), step, inlet_hw.tolist(), max_iterations)
        )
        root = Path(cache_dir or os.environ.get("DRAKE_FUNNELS_CACHE", "~/.cache/drake_funnels"))
        path = root.expanduser() / f"drone-interval-{key}"
    return path, bound, step, inlet_hw


def _cache_key(method: str, params: DroneParams, settings) -> str:
    import hashlib
    from pathlib import Path

    import drake_funnels

    digest = hashlib.sha256(repr((method, params, settings)).encode())
    root = Path(drake_funnels.__file__).parent
    for rel in ("drone.py", "systems", "primitives", "funnels"):
        for file in sorted((root / rel).rglob("*.py")) if (root / rel).is_dir() else [root / rel]:
            # verify.py checks funnels and sos.py makes SOS ones: neither makes these
            if file.name in ("verify.py", "sos.py"):
                continue
            digest.update(_code_fingerprint(file.read_text()).encode())
    return digest.hexdigest()[:16]


def _code_fingerprint(source: str) -> str:
    """The source's syntax tree without docstrings (comments are not in it): editing the
    documentation keeps the cached library, editing the code recomputes it."""
    import ast

    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


__all__ = [
    "DISTURBANCE_BOUND",
    "VERIFICATION_STEP",
    "FUNNEL_DISTURBANCE_FRACTION",
    "WHOLE_BOX_PRIMITIVES",
    "inlet_guess",
    "initial_inlet",
    "inlet_shape",
    "cruise_linearisation",
    "DroneParams",
    "closed_loop",
    "compute_interval_funnel",
    "funnel_library",
    "interval_error_dynamics",
    "piecewise_constant_disturbance",
    "primitive_library",
    "simulate",
]
