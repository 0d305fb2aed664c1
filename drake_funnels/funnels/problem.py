"""The funnel problem: the one object every funnel method takes, and the owner of the
disturbance box.

    problem = car.funnel_problem(car.primitive_library()["left"])
    funnel = compute_interval_funnel(problem)         # boxes for every w in problem.disturbance

A :class:`FunnelProblem` holds the closed loop (a Diagram with input port ``"w"``, output port
``"x"`` and, for a tracking controller, the reference input ``"r"``), the nominal (a
``MotionPrimitive`` and the map from reference to nominal state), the admissible disturbance
box, the inlet (the initial-state set at t = 0) and, optionally, a linear change of error
coordinates. Every funnel records the box it was built for (``Funnel.disturbance_bound``);
libraries, caches and certificates read it from there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import TrajectorySource

from drake_funnels.funnels.sets import Box, Ellipsoid, Parallelotope
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts.disturbances import check_bound
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

#: Closed loops with more states than this are evaluated by the interval tape
#: (``funnels.error_dynamics.tape``) rather than by lambdified SymPy derivatives, whose
#: Hessians grow too large to build.
SYMBOLIC_MAX_STATES = 6

#: The interval method's two evaluators of the error dynamics.
EVALUATORS = ("auto", "symbolic", "tape")


@dataclass(frozen=True, eq=False)
class DisturbanceBox:
    """The admissible disturbance set ``{w : |w_j| <= half_widths[j]}`` of a closed loop's input
    port ``"w"``: what a funnel, and every certificate built on it, holds for.

    Attributes:
        half_widths: (d,) non-negative half widths, in ``units``.
        names: (d,) names of the components (default ``w[0]``, ``w[1]``, ...).
        units: (d,) units of the components (default dimensionless, ``""``).
    """

    half_widths: np.ndarray
    names: tuple[str, ...] = ()
    units: tuple[str, ...] = ()

    def __post_init__(self):
        w = np.array(self.half_widths, dtype=float).reshape(-1)
        if np.ndim(self.half_widths) != 1 or w.size == 0:
            raise ValueError(
                f"DisturbanceBox.half_widths must be a non-empty vector, got {self.half_widths!r}"
            )
        check_bound(w, "half_widths", "DisturbanceBox.half_widths")
        w.setflags(write=False)
        names = tuple(self.names) or tuple(f"w[{j}]" for j in range(w.size))
        units = tuple(self.units) or ("",) * w.size
        for label, value in (("names", names), ("units", units)):
            if len(value) != w.size or not all(isinstance(v, str) for v in value):
                raise ValueError(
                    f"DisturbanceBox.{label} must be {w.size} strings (one per half width), "
                    f"got {value!r}"
                )
        object.__setattr__(self, "half_widths", w)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "units", units)

    @property
    def dim(self) -> int:
        return self.half_widths.size

    def scaled(self, fraction: float) -> DisturbanceBox:
        """The box with every half width multiplied by ``fraction`` in (0, 1]."""
        f = float(fraction)
        if not (np.isfinite(f) and 0 < f <= 1):
            raise ValueError(f"fraction must lie in (0, 1], got {fraction!r}")
        return dataclasses.replace(self, half_widths=f * self.half_widths)

    def describe(self) -> str:
        """``|w_x| <= 0.5 m/s, |w_y| <= 1 m/s, ...``: the box in words."""
        return ", ".join(
            f"|{name}| <= {value:.6g}" + (f" {unit}" if unit else "")
            for name, value, unit in zip(self.names, self.half_widths, self.units, strict=True)
        )

    def to_dict(self) -> dict:
        return {
            "half_widths": self.half_widths.tolist(),
            "names": list(self.names),
            "units": list(self.units),
        }

    @classmethod
    def from_dict(cls, d: dict) -> DisturbanceBox:
        if not isinstance(d, dict) or "half_widths" not in d:
            raise ValueError(f"a disturbance box needs a 'half_widths' entry, got {d!r}")
        return cls(d["half_widths"], tuple(d.get("names", ())), tuple(d.get("units", ())))

    def __eq__(self, other) -> bool:
        return (
            isinstance(other, DisturbanceBox)
            and np.array_equal(self.half_widths, other.half_widths)
            and self.names == other.names
            and self.units == other.units
        )

    def __hash__(self) -> int:
        return hash((self.half_widths.tobytes(), self.names, self.units))

    def __repr__(self) -> str:
        return f"DisturbanceBox({self.describe()})"


def as_disturbance_box(value) -> DisturbanceBox:
    """``value`` as a :class:`DisturbanceBox` (a box, or a vector of half widths)."""
    return value if isinstance(value, DisturbanceBox) else DisturbanceBox(value)


@dataclass(frozen=True, eq=False)
class FunnelProblem:
    """One funnel to compute: closed loop, nominal, disturbance box, inlet.

    Attributes:
        closed_loop: Diagram with input port ``"w"`` (the disturbance), output port ``"x"``
            (its continuous state) and, if its controller tracks a reference, input port
            ``"r"`` (the reference, which makes the Diagram time-invariant); it must convert to
            ``Expression`` (``TemplateSystem``s).
        primitive: the nominal: state, input and reference trajectories on [0, duration].
        nominal_map: ``r -> x_nom(r)`` in SymPy, the nominal state as a function of the
            reference (``reference_is_nominal`` when the reference is the nominal state).
        disturbance: the admissible disturbance box.
        inlet: the initial-state set at t = 0 (primitive-local frame).
        coordinates: optional (n, n) matrix P of linear error coordinates ``y = P e`` the
            interval method runs in (its inverse is enclosed rigorously); None for ``e``.
        evaluator: how the interval method evaluates the error dynamics: ``"symbolic"``
            (lambdified SymPy derivatives), ``"tape"`` (forward-mode interval differentiation
            of the expression graph) or ``"auto"`` (symbolic up to
            :data:`SYMBOLIC_MAX_STATES` states).
        prepared: the prepared error dynamics, shared by every problem made from this one with
            :meth:`with_primitive` / :meth:`with_inlet` (they share the closed loop).
    """

    closed_loop: Diagram
    primitive: MotionPrimitive
    nominal_map: Callable[[list], list]
    disturbance: DisturbanceBox
    inlet: Box | Parallelotope | Ellipsoid
    coordinates: np.ndarray | None = None
    evaluator: str = "auto"
    prepared: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        if not isinstance(self.closed_loop, Diagram):
            raise TypeError(
                f"FunnelProblem.closed_loop must be a Drake Diagram, got "
                f"{type(self.closed_loop).__name__}"
            )
        if not isinstance(self.primitive, MotionPrimitive):
            raise TypeError(
                f"FunnelProblem.primitive must be a MotionPrimitive, got "
                f"{type(self.primitive).__name__}"
            )
        if not callable(self.nominal_map):
            raise TypeError(f"FunnelProblem.nominal_map must be callable, got {self.nominal_map!r}")
        object.__setattr__(self, "disturbance", as_disturbance_box(self.disturbance))
        if not isinstance(self.inlet, Box | Parallelotope | Ellipsoid):
            raise TypeError(
                f"FunnelProblem.inlet must be a Box, Parallelotope or Ellipsoid, got "
                f"{type(self.inlet).__name__}"
            )
        n = self.primitive.num_states
        if self.inlet.dim != n:
            raise ValueError(f"inlet has {self.inlet.dim} dimensions, the primitive {n} states")
        if self.coordinates is not None:
            P = np.array(self.coordinates, dtype=float)
            if P.shape != (n, n) or not np.all(np.isfinite(P)):
                raise ValueError(f"coordinates must be a finite {n}x{n} matrix, got {P.shape}")
            if np.linalg.matrix_rank(P) < n:
                raise ValueError("coordinates must be an invertible matrix")
            P.setflags(write=False)
            object.__setattr__(self, "coordinates", P)
        if self.evaluator not in EVALUATORS:
            raise ValueError(f"evaluator must be one of {EVALUATORS}, got {self.evaluator!r}")

    # -- variants --------------------------------------------------------------------------
    def with_primitive(self, primitive: MotionPrimitive) -> FunnelProblem:
        """The same closed loop, box and inlet around another primitive."""
        return dataclasses.replace(self, primitive=primitive)

    def with_inlet(self, inlet) -> FunnelProblem:
        """The same problem from another inlet."""
        return dataclasses.replace(self, inlet=inlet)

    # -- prepared pieces ---------------------------------------------------------------------
    @property
    def num_states(self) -> int:
        return self.primitive.num_states

    @property
    def disturbance_bound(self) -> np.ndarray:
        """(d,) half widths of :attr:`disturbance`."""
        return self.disturbance.half_widths

    def dynamics(self) -> ClosedLoopDynamics:
        """x' = f(x, w, r) of the closed loop (built once)."""
        if "dynamics" not in self.prepared:
            dynamics = ClosedLoopDynamics.from_diagram(self.closed_loop)
            if dynamics.num_disturbances != self.disturbance.dim:
                raise ValueError(
                    f"the disturbance box has {self.disturbance.dim} components, port 'w' of "
                    f"{self.closed_loop.get_name()!r} has {dynamics.num_disturbances}"
                )
            self.prepared["dynamics"] = dynamics
        return self.prepared["dynamics"]

    def simulation_diagram(self) -> Diagram:
        """The closed loop with its reference generated from the primitive (a
        ``TrajectorySource`` into port "r", if it has one): ports "w" and "x", time-varying;
        what Drake's ``Simulator`` runs to check the funnel (a new Diagram per call)."""
        loop = self.closed_loop
        if not loop.HasInputPort("r"):
            return loop
        builder = DiagramBuilder()
        added = builder.AddNamedSystem("closed_loop", loop.Clone())  # the problem keeps its own
        source = builder.AddNamedSystem(
            "reference",
            TrajectorySource(
                self.primitive.reference_trajectory,
                output_derivative_order=self.primitive.reference_derivative_order,
            ),
        )
        builder.Connect(source.get_output_port(), added.GetInputPort("r"))
        builder.ExportInput(added.GetInputPort("w"), "w")
        builder.ExportOutput(added.GetOutputPort("x"), "x")
        diagram = builder.Build()
        diagram.set_name(f"{loop.get_name()}[{self.primitive.name}]")
        return diagram

    def interval_evaluator(self) -> str:
        """``"symbolic"`` or ``"tape"``: :attr:`evaluator` with ``"auto"`` resolved."""
        if self.evaluator != "auto":
            return self.evaluator
        small = self.num_states <= SYMBOLIC_MAX_STATES and self.coordinates is None
        return "symbolic" if small else "tape"


def reference_is_nominal(r: Sequence) -> list:
    """The nominal map of a problem whose reference is the nominal state itself."""
    return list(r)


__all__ = [
    "DisturbanceBox",
    "EVALUATORS",
    "FunnelProblem",
    "SYMBOLIC_MAX_STATES",
    "as_disturbance_box",
    "reference_is_nominal",
]
