"""The symbolic form x' = f(x, w, r) of a closed-loop Diagram, and fast numpy versions of it.

A closed-loop Diagram (plant + controller) with an input port "w" (disturbance), an output port
"x" equal to its continuous state, and optionally an input port "r" (the controller's
reference, which makes the Diagram time-invariant) is converted to ``Expression`` with
``ToSymbolic()``; its time derivatives with symbolic state, disturbance and reference are the
single source from which the batched twin and the funnel methods are generated
(``to_sympy`` + ``sympy.lambdify``), so no equation is ever copied by hand.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import sympy
from pydrake.symbolic import Expression, MakeVectorVariable, Variable, to_sympy
from pydrake.systems.framework import Diagram


@dataclass
class ClosedLoopDynamics:
    """x' = f(x, w, r) extracted from a Diagram.

    Attributes:
        state: symbolic state variables (n,).
        disturbance: symbolic disturbance variables (d,).
        reference: symbolic reference variables (k,), empty if the Diagram has no "r" port.
        xdot: the time derivatives as Drake ``Expression`` (n,).
        time_invariant: True when the Diagram exposes its reference as port "r" or has none.
    """

    state: np.ndarray
    disturbance: np.ndarray
    reference: np.ndarray
    xdot: np.ndarray
    name: str = ""
    _numpy_f: Callable | None = field(default=None, repr=False)

    @property
    def num_states(self) -> int:
        return len(self.state)

    @property
    def num_disturbances(self) -> int:
        return len(self.disturbance)

    @property
    def num_reference(self) -> int:
        return len(self.reference)

    @classmethod
    def from_diagram(cls, diagram: Diagram) -> ClosedLoopDynamics:
        """Reads the symbolic closed loop of ``diagram`` (ports "w", "x", optional "r")."""
        for port in ("w",):
            if not diagram.HasInputPort(port):
                raise ValueError(
                    f"diagram {diagram.get_name()!r} has no input port {port!r}; closed loops "
                    "must export the disturbance as input port 'w'"
                )
        if not diagram.HasOutputPort("x"):
            raise ValueError(f"diagram {diagram.get_name()!r} has no output port 'x'")
        symbolic = diagram.ToSymbolicMaybe()
        if symbolic is None:
            raise TypeError(
                f"diagram {diagram.get_name()!r} does not convert to symbolic Expression; these "
                f"of its systems do not: {_non_symbolic_systems(diagram)}. The funnel methods "
                "and the batched twin read the dynamics symbolically: write each LeafSystem as "
                "a scalar-convertible pydrake.systems.scalar_conversion.TemplateSystem (as "
                "drake_funnels.systems.bicycle does: @TemplateSystem.define, _construct(self, "
                "converter=None), _construct_copy(self, other, converter=None), and dynamics "
                "written with pydrake.math / pydrake.symbolic functions such as sin, cos, "
                "atan2, not numpy's or math's)"
            )
        context = symbolic.CreateDefaultContext()
        n = context.num_continuous_states()
        if n == 0:
            raise ValueError(f"diagram {diagram.get_name()!r} has no continuous state")
        if context.num_discrete_state_groups() > 0 or context.num_abstract_states() > 0:
            raise ValueError("closed loops with discrete or abstract state are not supported")
        x = MakeVectorVariable(n, "x")
        w = MakeVectorVariable(symbolic.GetInputPort("w").size(), "w")
        r = (
            MakeVectorVariable(symbolic.GetInputPort("r").size(), "r")
            if symbolic.HasInputPort("r")
            else np.array([], dtype=object)
        )
        context.SetContinuousState([Expression(v) for v in x])
        symbolic.GetInputPort("w").FixValue(context, [Expression(v) for v in w])
        if len(r):
            symbolic.GetInputPort("r").FixValue(context, [Expression(v) for v in r])
        for i in range(symbolic.num_input_ports()):
            name = symbolic.get_input_port(i).get_name()
            if name not in ("w", "r"):
                raise ValueError(f"closed loop has an unexpected input port {name!r}")
        output = symbolic.GetOutputPort("x").Eval(context)
        if len(output) != n or not all(
            o.EqualTo(Expression(v)) for o, v in zip(output, x, strict=True)
        ):
            raise ValueError("the closed loop's output port 'x' must be its continuous state")
        xdot = symbolic.EvalTimeDerivatives(context).CopyToVector()
        return cls(state=x, disturbance=w, reference=r, xdot=xdot, name=diagram.get_name())

    def variables(self) -> list[Variable]:
        return [*self.state, *self.disturbance, *self.reference]

    def same_function_as(self, other: ClosedLoopDynamics, num_points: int = 3) -> bool:
        """Whether ``other`` computes the same f(x, w, r) (e.g. the reference-as-input closed
        loops of two primitives of one robot): the same dimensions and, at ``num_points``
        random points (x, w, r in [-1, 1]), bit-identical derivatives, each evaluated by Drake
        (``Expression.Evaluate``, ~0.03 s for the drone). Structural comparison of the
        expressions takes minutes on the drone's; two different functions that agree bit for
        bit at random points are not expected, and the twin is checked against ``Simulator``
        anyway."""
        if (self.num_states, self.num_disturbances, self.num_reference) != (
            other.num_states,
            other.num_disturbances,
            other.num_reference,
        ):
            return False
        rng = np.random.default_rng(0)
        for _ in range(num_points):
            values = rng.uniform(-1.0, 1.0, len(self.variables()))
            mine = dict(zip(self.variables(), values, strict=True))
            theirs = dict(zip(other.variables(), values, strict=True))
            a = np.array([e.Evaluate(mine) for e in self.xdot])
            b = np.array([e.Evaluate(theirs) for e in other.xdot])
            if not np.array_equal(a, b, equal_nan=True):
                return False
        return True

    def shares_numpy_function_with(self, other: ClosedLoopDynamics) -> bool:
        """Whether this and ``other`` call one lambdified numpy function
        (:meth:`share_numpy_function`)."""
        return self._numpy_f is not None and self._numpy_f is other._numpy_f

    def share_numpy_function(self, other: ClosedLoopDynamics) -> None:
        """Uses ``other``'s numpy function (lambdified once) for this one; only for
        :meth:`same_function_as` dynamics (a ValueError otherwise)."""
        if not self.same_function_as(other):
            raise ValueError(f"{self.name!r} and {other.name!r} are not the same function")
        self._numpy_f = other.numpy_function()

    def sympy_form(self):
        """(symbols, expressions) of f in SymPy, symbols ordered as x, w, r."""
        memo: dict = {}
        symbols = [to_sympy(v, memo=memo) for v in self.variables()]
        exprs = [to_sympy(e, memo=memo) for e in self.xdot]
        return symbols, exprs

    def numpy_function(self) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
        """f(x (N, n), w (N, d), r (N, k) or (k,)) -> x' (N, n), vectorised with numpy."""
        if self._numpy_f is None:
            symbols, exprs = self.sympy_form()
            raw = sympy.lambdify(symbols, exprs, modules="numpy", cse=True)
            n, d = self.num_states, self.num_disturbances

            def f(x: np.ndarray, w: np.ndarray, r: np.ndarray | None = None) -> np.ndarray:
                x = np.asarray(x, dtype=float)
                w = np.broadcast_to(np.asarray(w, dtype=float), x.shape[:-1] + (d,))
                cols = [x[..., i] for i in range(n)] + [w[..., j] for j in range(d)]
                if self.num_reference:
                    r = np.broadcast_to(
                        np.asarray(r, dtype=float), x.shape[:-1] + (self.num_reference,)
                    )
                    cols += [r[..., k] for k in range(self.num_reference)]
                out = raw(*cols)
                return np.stack([np.broadcast_to(o, x.shape[:-1]) for o in out], axis=-1)

            self._numpy_f = f
        return self._numpy_f


def _non_symbolic_systems(diagram: Diagram) -> list[str]:
    """Names and types of the leaf systems of ``diagram`` without an Expression form."""
    bad = []
    for system in diagram.GetSystems():
        if isinstance(system, Diagram):
            bad += _non_symbolic_systems(system)
        elif system.ToSymbolicMaybe() is None:
            bad.append(f"{system.get_name()!r} ({type(system).__name__})")
    return bad
