"""Full 12-state quadrotor with an additive disturbance, as a scalar-templated LeafSystem.

The model, state layout, input and default parameters are those of Drake's
``pydrake.examples.QuadrotorPlant`` (checked in ``tests/test_quadrotor.py``):

    state x = (p [m], rpy [rad], p' [m/s], rpy' [rad/s]),   12 numbers,

with ``p`` the body origin in the world frame W (z up) and ``rpy`` Drake's roll-pitch-yaw
(``R_WB = Rz(yaw) Ry(pitch) Rx(roll)``). The input "u" holds four propeller commands; propeller
``i`` pushes ``kF u_i`` [N] along body +z and twists ``kM u_i`` [N m] about it, with the
propellers on the body axes +x, +y, -x, -y (index 0..3) at distance ``arm_length``:

    thrust = kF (u0 + u1 + u2 + u3)
    M_B    = (L kF (u1 - u3),  L kF (u2 - u0),  kM (u0 - u1 + u2 - u3))

    p''         = R_WB (0, 0, thrust) / m - (0, 0, g) + w[0:3]        (world frame)
    I alpha_B   = M_B + w[3:6] - omega_B x (I omega_B)               (body frame)

The optional input "w" (unconnected means zero) is the paper's wind disturbance: ``w[0:3]`` a
linear acceleration [m/s^2] in the world frame, ``w[3:6]`` a body moment [N m] in the body
frame. ``rpy''`` follows from ``alpha_B`` by the roll-pitch-yaw kinematics
(:func:`rpy_ddt_from_angular_accel_in_child`), singular only at pitch = +-pi/2.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RollPitchYaw_, RotationMatrix_, cos, sin, sqrt
from pydrake.symbolic import Expression
from pydrake.systems.framework import LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

NUM_STATES = 12
NUM_INPUTS = 4
NUM_DISTURBANCES = 6


def _default_inertia() -> np.ndarray:
    return np.diag([0.0015, 0.0025, 0.0035])


@dataclass(frozen=True, eq=False)
class QuadrotorParams:
    """Physical parameters; the defaults are Drake's ``QuadrotorPlant()`` defaults.

    Attributes:
        mass: [kg].
        arm_length: distance from the centre of mass to each propeller axis [m].
        inertia: 3x3 rotational inertia about the centre of mass, body frame [kg m^2];
            symmetric positive definite.
        kF: propeller force per unit command [N].
        kM: propeller moment (about body z) per unit command [N m].
        gravity: [m/s^2], acting along world -z. Drake's plant fixes 9.81.
    """

    mass: float = 0.775
    arm_length: float = 0.15
    inertia: np.ndarray = field(default_factory=_default_inertia)
    kF: float = 1.0
    kM: float = 0.0245
    gravity: float = 9.81

    def __post_init__(self):
        for name in ("mass", "arm_length", "kF", "kM"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"QuadrotorParams.{name} must be positive, got {value!r}")
        if not (np.isfinite(self.gravity) and self.gravity >= 0):
            raise ValueError(
                f"QuadrotorParams.gravity must be finite and >= 0, got {self.gravity!r}"
            )
        inertia = np.array(self.inertia, dtype=float)
        if inertia.shape != (3, 3):
            raise ValueError(
                f"QuadrotorParams.inertia must be 3x3, got shape {inertia.shape}: {self.inertia!r}"
            )
        if not np.all(np.isfinite(inertia)) or not np.allclose(inertia, inertia.T):
            raise ValueError(f"QuadrotorParams.inertia must be symmetric, got {self.inertia!r}")
        if np.linalg.eigvalsh(inertia).min() <= 0:
            raise ValueError(
                f"QuadrotorParams.inertia must be positive definite, got {self.inertia!r}"
            )
        inertia.setflags(write=False)
        object.__setattr__(self, "inertia", inertia)

    def _key(self) -> tuple:
        return (self.mass, self.arm_length, self.inertia.tobytes(), self.kF, self.kM, self.gravity)

    def __eq__(self, other) -> bool:
        return isinstance(other, QuadrotorParams) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def mixer(self) -> np.ndarray:
        """The 4x4 matrix A with ``(thrust [N], M_B [N m]) = A u`` (u: propeller commands)."""
        kF, kM, L = self.kF, self.kM, self.arm_length
        return np.array(
            [
                [kF, kF, kF, kF],
                [0.0, L * kF, 0.0, -L * kF],
                [-L * kF, 0.0, L * kF, 0.0],
                [kM, -kM, kM, -kM],
            ]
        )

    def inverse_mixer(self) -> np.ndarray:
        """``A^-1``: propeller commands from (thrust [N], M_B [N m])."""
        return np.linalg.inv(self.mixer())

    def hover_command(self) -> np.ndarray:
        """Propeller commands that hold a level hover."""
        return np.full(4, self.mass * self.gravity / (4 * self.kF))

    @classmethod
    def from_drake(cls, plant) -> QuadrotorParams:
        """The parameters of a ``pydrake.examples.QuadrotorPlant``."""
        return cls(
            mass=plant.m(),
            arm_length=plant.length(),
            inertia=np.array(plant.inertia()),
            kF=plant.force_constant(),
            kM=plant.moment_constant(),
            gravity=plant.g(),
        )


def object_arithmetic_guard(T):
    """A context for numpy arithmetic on scalar type ``T``.

    For ``T = Expression`` numpy's floating-point status flags say nothing about the result,
    yet Drake's symbolic sparsity inspection (run by ``DiagramBuilder.Build`` to find direct
    feedthrough) can leave a stale "invalid" flag that numpy then reports as a spurious
    RuntimeWarning; silence it there only.
    """
    return np.errstate(invalid="ignore") if T is Expression else contextlib.nullcontext()


def cross(a, b) -> np.ndarray:
    """``a x b`` for 3-vectors of any scalar type."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def rotation_matrix_from_rpy(rpy, T=float) -> np.ndarray:
    """``R_WB`` (3x3) for Drake roll-pitch-yaw angles [rad]."""
    return RotationMatrix_[T](RollPitchYaw_[T](np.asarray(rpy))).matrix()


def angular_velocity_in_child_from_rpy_dt(rpy, rpy_dt, T=float) -> np.ndarray:
    """``omega_B`` [rad/s], the body's angular velocity in W expressed in B."""
    return RollPitchYaw_[T](np.asarray(rpy)).CalcAngularVelocityInChildFromRpyDt(np.asarray(rpy_dt))


def rpy_ddt_from_angular_accel_in_child(rpy, rpy_dt, alpha_B) -> np.ndarray:
    """``rpy''`` [rad/s^2] from the angular acceleration ``alpha_B`` expressed in B.

    With ``omega_B = N(rpy) rpy'`` (N's rows: (1, 0, -sp), (0, cr, sr cp), (0, -sr, cr cp)),
    ``rpy'' = N^-1 (alpha_B - N' rpy')``. Written out, without branches, so that it holds for
    every scalar type (Drake's ``RollPitchYaw.CalcRpyDDtFromAngularAccelInChild`` checks for
    gimbal lock, which an ``Expression`` cannot answer). Singular at cos(pitch) = 0.
    """
    sr, cr = sin(rpy[0]), cos(rpy[0])
    sp, cp = sin(rpy[1]), cos(rpy[1])
    rd, pd, yd = rpy_dt[0], rpy_dt[1], rpy_dt[2]
    # a = alpha_B - N' rpy'.
    a0 = alpha_B[0] + cp * pd * yd
    a1 = alpha_B[1] + sr * rd * pd - cr * cp * rd * yd + sr * sp * pd * yd
    a2 = alpha_B[2] + cr * rd * pd + sr * cp * rd * yd + cr * sp * pd * yd
    # N^-1 = [[1, sr sp/cp, cr sp/cp], [0, cr, -sr], [0, sr/cp, cr/cp]].
    yaw_dd = (sr * a1 + cr * a2) / cp
    return np.array([a0 + sp * yaw_dd, cr * a1 - sr * a2, yaw_dd])


def attitude_from_thrust_and_yaw(thrust_direction, yaw) -> np.ndarray:
    """``R_WB`` whose z axis is along ``thrust_direction`` (any length > 0) and whose
    roll-pitch-yaw yaw angle is ``yaw`` [rad].

    ``z_B = t / |t|``; ``x_B`` is perpendicular to ``y_C = (-sin yaw, cos yaw, 0)`` (so its
    horizontal projection points along ``(cos yaw, sin yaw)``, Drake's Z-Y-X convention);
    ``y_B = z_B x x_B``. Smooth (no branches) away from ``t = 0`` and ``z_B = +-y_C``.
    Mellinger and Kumar (2011) use ``y_B`` perpendicular to ``x_C`` instead, which is the yaw of
    a Z-X-Y convention; both agree at zero roll and pitch.
    """
    t = np.asarray(thrust_direction)
    z_B = t / sqrt(t.dot(t))
    y_C = np.array([-sin(yaw), cos(yaw), 0.0 * yaw])
    x_B = cross(y_C, z_B)
    x_B = x_B / sqrt(x_B.dot(x_B))
    y_B = cross(z_B, x_B)
    return np.column_stack([x_B, y_B, z_B])


@dataclass(frozen=True)
class FlatNominal:
    """What the flat outputs ``sigma = (x, y, z, yaw)`` and four derivatives fix.

    Attributes (vectors in W unless marked B):
        position, velocity, acceleration: [m], [m/s], [m/s^2].
        R_WB: attitude (3x3).
        omega_B: angular velocity, body frame [rad/s].
        alpha_B: angular acceleration, body frame [rad/s^2].
        thrust: total propeller force [N].
        moment_B: total propeller moment, body frame [N m].
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    R_WB: np.ndarray
    omega_B: np.ndarray
    alpha_B: np.ndarray
    thrust: object
    moment_B: np.ndarray


def differential_flatness(flat, params: QuadrotorParams) -> FlatNominal:
    """The quadrotor's differential flatness (Mellinger and Kumar 2011, Sec. III).

    ``flat`` is (5, 4): row k holds the k-th time derivative of ``(x, y, z, yaw)``. Any scalar
    type. With ``t = p'' + g e3`` (``tau = |t|``) and the attitude of
    :func:`attitude_from_thrust_and_yaw`, ``R' = R hat(omega_B)`` gives

        omega_1 = -y_B . t' / tau,   omega_2 = x_B . t' / tau,
        omega_3 = (omega_2 z_B . y_C + yaw' x_B . x_C) / (y_B . y_C)   (from x_B . y_C = 0),

    and differentiating these once more (``t'' = snap``) gives ``alpha_B``. The moment is
    ``I alpha_B + omega_B x I omega_B``, the thrust ``m tau``.
    """
    flat = np.asarray(flat)
    m, g, inertia = params.mass, params.gravity, params.inertia
    yaw, yaw_d, yaw_dd = flat[0, 3], flat[1, 3], flat[2, 3]
    t = flat[2, 0:3] + np.array([0.0, 0.0, g])
    t_d, t_dd = flat[3, 0:3], flat[4, 0:3]
    R = attitude_from_thrust_and_yaw(t, yaw)
    x_B, y_B, z_B = R[:, 0], R[:, 1], R[:, 2]
    x_C = np.array([cos(yaw), sin(yaw), 0.0 * yaw])
    y_C = np.array([-sin(yaw), cos(yaw), 0.0 * yaw])
    tau = sqrt(t.dot(t))
    tau_d = z_B.dot(t_d)
    c1, c2, c3 = z_B.dot(y_C), x_B.dot(x_C), y_B.dot(y_C)
    w1 = -y_B.dot(t_d) / tau
    w2 = x_B.dot(t_d) / tau
    w3 = (w2 * c1 + yaw_d * c2) / c3
    a1 = (-y_B.dot(t_dd) + w3 * x_B.dot(t_d) - 2 * w1 * tau_d) / tau
    a2 = (x_B.dot(t_dd) + w3 * y_B.dot(t_d) - 2 * w2 * tau_d) / tau
    c1_d = -w1 * c3 - yaw_d * z_B.dot(x_C)
    c2_d = w3 * y_B.dot(x_C) - w2 * z_B.dot(x_C)
    c3_d = w1 * c1 - yaw_d * y_B.dot(x_C)
    a3 = (a2 * c1 + w2 * c1_d + yaw_dd * c2 + yaw_d * c2_d - w3 * c3_d) / c3
    omega_B = np.array([w1, w2, w3])
    alpha_B = np.array([a1, a2, a3])
    moment_B = inertia @ alpha_B + cross(omega_B, inertia @ omega_B)
    return FlatNominal(
        position=flat[0, 0:3],
        velocity=flat[1, 0:3],
        acceleration=flat[2, 0:3],
        R_WB=R,
        omega_B=omega_B,
        alpha_B=alpha_B,
        thrust=m * tau,
        moment_B=moment_B,
    )


@TemplateSystem.define("QuadrotorPlant_")
def QuadrotorPlant_(T):
    class Impl(LeafSystem_[T]):
        """Quadrotor. Input ports "u" (4 propeller commands), "w" (6: linear acceleration
        [m/s^2] in W, moment [N m] in B; optional, unconnected means zero). Output port "x"
        (12: p, rpy, p', rpy'). See the module docstring for the equations."""

        def _construct(self, params: QuadrotorParams | None = None, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.params = params if params is not None else QuadrotorParams()
            self._mixer = self.params.mixer()
            self._inertia = self.params.inertia
            self._inertia_inv = np.linalg.inv(self.params.inertia)
            self.DeclareVectorInputPort("u", NUM_INPUTS)
            self.DeclareVectorInputPort("w", NUM_DISTURBANCES)
            state_index = self.DeclareContinuousState(NUM_STATES)
            self.DeclareStateOutputPort("x", state_index)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.params, converter=converter)

        def DoCalcTimeDerivatives(self, context, derivatives):
            with object_arithmetic_guard(T):
                self._calc_time_derivatives(context, derivatives)

        def _calc_time_derivatives(self, context, derivatives):
            x = context.get_continuous_state_vector().CopyToVector()
            u = self.get_input_port(0).Eval(context)
            w_port = self.get_input_port(1)
            w = w_port.Eval(context) if w_port.HasValue(context) else np.zeros(NUM_DISTURBANCES)
            m, g = self.params.mass, self.params.gravity
            rpy, v, rpy_dt = x[3:6], x[6:9], x[9:12]
            wrench = self._mixer @ u  # (thrust, M_B)
            R_WB = rotation_matrix_from_rpy(rpy, T)
            p_ddt = R_WB[:, 2] * (wrench[0] / m) + w[0:3] - np.array([0.0, 0.0, g])
            omega_B = angular_velocity_in_child_from_rpy_dt(rpy, rpy_dt, T)
            moment_B = wrench[1:4] + w[3:6] - cross(omega_B, self._inertia @ omega_B)
            alpha_B = self._inertia_inv @ moment_B
            rpy_ddt = rpy_ddt_from_angular_accel_in_child(rpy, rpy_dt, alpha_B)
            derivatives.get_mutable_vector().SetFromVector(
                np.concatenate([v, rpy_dt, p_ddt, rpy_ddt])
            )

    return Impl


QuadrotorPlant = QuadrotorPlant_[None]  # the float instantiation
__all__ = [
    "NUM_DISTURBANCES",
    "NUM_INPUTS",
    "NUM_STATES",
    "QuadrotorParams",
    "QuadrotorPlant",
    "QuadrotorPlant_",
    "FlatNominal",
    "angular_velocity_in_child_from_rpy_dt",
    "attitude_from_thrust_and_yaw",
    "differential_flatness",
    "cross",
    "object_arithmetic_guard",
    "rotation_matrix_from_rpy",
    "rpy_ddt_from_angular_accel_in_child",
]
