"""The car's funnel library (composability, persistence) and the interval method on a linear
system whose reachable set is known exactly. Budget: ~60 s (the library is cached on disk by
``car.funnel_library``; a cold computation takes ~50 s).
"""

import numpy as np
import pytest
from pydrake.systems.framework import DiagramBuilder, LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem
from pydrake.trajectories import PiecewisePolynomial
from scipy.linalg import expm

from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.interval import compute_interval_funnel
from drake_funnels.funnels.library import (
    FunnelLibrary,
    NotComposableError,
    enclose_in_inlet_shape,
)
from drake_funnels.funnels.problem import FunnelProblem
from drake_funnels.funnels.sets import Box, Parallelotope, Zonotope
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.robots import car


@pytest.fixture(scope="module")
def library():
    return car.funnel_library()


def test_library_is_composable(library):
    assert library.names == ["left", "keep", "right"]
    library.check_composable()
    assert library.composability_matrix().all()
    for name in library.names:
        outlet = library.outlet_in_next_frame(name)
        assert outlet.is_subset_of(library.inlet)
        assert library[name].method == "interval"


def test_lane_fit_and_steering(library):
    """Every funnel keeps the rotated footprint inside half a lane (2 m)."""
    for funnel in library:
        dev = funnel.deviation_bounds().max(axis=0)
        assert dev[1] + 2.5 * np.sin(dev[2]) + 1.0 * np.cos(dev[2]) < 2.0


def test_save_load_and_hash(library, tmp_path):
    path = library.save(tmp_path / "lib")
    loaded = FunnelLibrary.load(path)
    assert loaded.hash() == library.hash()
    loaded.check_composable()
    # tampering with a stored funnel is detected
    data = dict(np.load(path / "keep.npz"))
    data["interval_hi"] = data["interval_hi"] * 0.99
    np.savez(path / "keep.npz", **data)
    with pytest.raises(ValueError, match="does not match its recorded hash"):
        FunnelLibrary.load(path)


def test_no_fixed_point_is_reported():
    primitives = car.primitive_library()
    shrinking = {"calls": 0}

    def grows(primitive, inlet):  # a fake method whose outlet is always 2x the inlet
        shrinking["calls"] += 1
        z = inlet.as_zonotope()
        return _fake_funnel(
            primitive, inlet, Zonotope(z.center + primitive.end_displacement, 2 * z.generators)
        )

    with pytest.raises(NotComposableError, match="no common inlet within 3 iterations"):
        FunnelLibrary.compute(
            primitives,
            grows,
            Box.from_center(np.zeros(3), [0.1] * 3),
            max_iterations=3,
            progress=False,
        )
    assert shrinking["calls"] == 9


def _halving(primitive, inlet):
    """A fake method whose outlet is the inlet halved about its centre, moved to the end."""
    import os

    z = inlet.as_zonotope()
    outlet = Zonotope(z.center + primitive.end_displacement, 0.5 * z.generators)
    funnel = _fake_funnel(primitive, inlet, outlet)
    funnel.metadata["pid"] = os.getpid()
    return funnel


def test_compute_all_computes_each_iteration_at_once():
    primitives = car.primitive_library()
    inlet = Box.from_center(np.zeros(3), [0.1] * 3)
    calls = []

    def compute_all(prims, current):
        calls.append(([p.name for p in prims], current))
        return [_halving(p, current) for p in prims]

    sequential = FunnelLibrary.compute(primitives, _halving, inlet, progress=False)
    batched = FunnelLibrary.compute(
        primitives, _unused, inlet, progress=False, compute_all=compute_all
    )
    assert batched.hash() == sequential.hash()
    assert [names for names, _ in calls] == [["left", "keep", "right"]] * len(calls)
    with pytest.raises(ValueError, match="compute_all returned 2 funnels for 3 primitives"):
        FunnelLibrary.compute(
            primitives,
            _unused,
            inlet,
            progress=False,
            compute_all=lambda prims, current: [_halving(p, current) for p in prims[:2]],
        )


def _unused(primitive, inlet):
    raise AssertionError("compute_all replaces compute_funnel")


def test_library_workers_are_forked_processes_that_agree():
    """``FunnelLibrary.compute(workers=2)`` (what ``drone.funnel_library(workers=...)``
    uses): each funnel computed in a worker process (which inherits the funnel function), the
    library the same as computed in turn."""
    import os

    from drake_funnels.robots import drone

    primitives = car.primitive_library()
    inlet = Box.from_center(np.zeros(3), [0.1] * 3)
    settings = {"progress": False, "max_iterations": 4}
    sequential = FunnelLibrary.compute(primitives, _halving, inlet, **settings)
    forked = FunnelLibrary.compute(primitives, _halving, inlet, workers=2, **settings)
    assert forked.hash() == sequential.hash()
    pids = {forked[name].metadata["pid"] for name in forked.names}
    assert os.getpid() not in pids
    with pytest.raises(ValueError, match="workers must be a positive integer, got 0"):
        drone.funnel_library(workers=0, cache_dir=False)
    with pytest.raises(ValueError, match="workers must be a positive integer, got 1.5"):
        FunnelLibrary.compute(primitives, _halving, inlet, workers=1.5, **settings)


def _fake_funnel(primitive, inlet, outlet_zonotope):
    lo, hi = outlet_zonotope.bounding_box()
    return Funnel(
        primitive.name,
        np.array([0.0, 2.0]),
        lo[None],
        hi[None],
        np.zeros((2, 3)),
        inlet,
        Box(lo, hi),
        "fake",
        "none",
        np.zeros(3),
        arrays={
            "outlet_center": outlet_zonotope.center,
            "outlet_generators": outlet_zonotope.generators,
        },
    )


def test_parallelotope_and_zonotope_sets():
    P = Parallelotope(np.array([[1.0, 0.5], [0.0, 1.0]]), [-1, -1], [1, 1])
    assert P.contains(P.corners() * 0.999).all()
    assert not P.contains(P.corners() * 1.01).any()
    Z = Zonotope([0.0, 0.0], np.array([[0.5, 0.1], [0.0, 0.5]]))
    assert Z.is_subset_of(P)
    assert not Zonotope([0.0, 0.0], 3 * np.eye(2)).is_subset_of(P)
    with pytest.raises(ValueError, match="inverted"):
        Parallelotope(np.eye(2), [1, 0], [0, 1])


def test_enclosing_in_the_inlet_shape_keeps_its_matrix():
    """``enclose_in_inlet_shape``: the next inlet has the inlet's M, holds every zonotope,
    is tight (each zonotope's support bound reached on some side, up to the margin), and
    refuses a Box."""
    M = np.array([[1.0, 0.0], [-1.0, 0.4]])
    inlet = Parallelotope(M, [-1.0, -1.0], [1.0, 1.0])
    zonotopes = [
        Zonotope([0.1, 0.0], np.array([[0.3, 0.0], [0.2, 0.1]])),
        Zonotope([-0.2, 0.1], np.array([[0.1, 0.05], [0.0, 0.3]])),
    ]
    margin = 0.03
    nxt = enclose_in_inlet_shape(zonotopes, inlet, margin)
    np.testing.assert_array_equal(nxt.M, M)
    assert all(z.is_subset_of(nxt) for z in zonotopes)
    bounds = np.array([z.support_bounds(M) for z in zonotopes])  # (zonotope, lo/hi, row)
    lo, hi = bounds[:, 0].min(axis=0), bounds[:, 1].max(axis=0)
    np.testing.assert_allclose(nxt.hi - nxt.lo, (1 + margin) * (hi - lo))
    np.testing.assert_allclose(nxt.lo + nxt.hi, lo + hi)
    # Corners of the zonotopes (in M x) reach the un-grown bounds.
    corners = (
        np.vstack(
            [
                z.center + z.generators @ np.array(s)
                for z in zonotopes
                for s in ([1, 1], [1, -1], [-1, 1], [-1, -1])
            ]
        )
        @ M.T
    )
    np.testing.assert_allclose(corners.min(axis=0), lo, atol=1e-12)
    np.testing.assert_allclose(corners.max(axis=0), hi, atol=1e-12)
    with pytest.raises(TypeError, match="Parallelotope inlet"):
        enclose_in_inlet_shape(zonotopes, Box([-1.0, -1.0], [1.0, 1.0]), margin)


# -- a linear system with a known reachable set ---------------------------------------------
A = np.array([[0.0, 1.0], [-4.0, -2.0]])
GAMMA = np.array([0.1, 0.5])


@TemplateSystem.define("LinearPlant_")
def LinearPlant_(T):
    class Impl(LeafSystem_[T]):
        """x' = A x + w, with a reference port "r" the dynamics ignore."""

        def _construct(self, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.DeclareVectorInputPort("w", 2)
            self.DeclareVectorInputPort("r", 1)
            index = self.DeclareContinuousState(2)
            self.DeclareStateOutputPort("x", index)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, converter=converter)

        def DoCalcTimeDerivatives(self, context, derivatives):
            x = context.get_continuous_state_vector().CopyToVector()
            w = self.get_input_port(0).Eval(context)
            xdot = [A[i, 0] * x[0] + A[i, 1] * x[1] + w[i] for i in range(2)]
            derivatives.get_mutable_vector().SetFromVector(np.array(xdot))

    return Impl


def _linear_diagram():
    builder = DiagramBuilder()
    plant = builder.AddSystem(LinearPlant_[None]())
    builder.ExportInput(plant.GetInputPort("w"), "w")
    builder.ExportInput(plant.GetInputPort("r"), "r")
    builder.ExportOutput(plant.GetOutputPort("x"), "x")
    return builder.Build()


def test_linear_system_enclosure_is_near_exact():
    """From x(0) = 0 the exact support of the reachable set at time t in direction e_i is
    sum_j gamma_j int_0^t |(e^{A s})_ij| ds; the funnel contains it and is within 3%."""
    T = 2.0
    zeros2 = PiecewisePolynomial.FirstOrderHold([0.0, T], np.zeros((2, 2)))
    zeros1 = PiecewisePolynomial.FirstOrderHold([0.0, T], np.zeros((1, 2)))
    primitive = MotionPrimitive("linear", T, zeros2, zeros2, zeros1, 0, np.zeros(2))
    problem = FunnelProblem(
        _linear_diagram(),
        primitive,
        lambda r: [0 * r[0], 0 * r[0]],
        GAMMA,
        Box(np.zeros(2), np.zeros(2)),
    )
    funnel = compute_interval_funnel(problem)
    s = np.linspace(0.0, T, 20001)
    phi = np.stack([expm(A * si) for si in s])
    exact = np.trapezoid(np.abs(phi), s, axis=0) @ GAMMA
    hi = funnel.arrays["point_error_hi"][-1]
    lo = funnel.arrays["point_error_lo"][-1]
    np.testing.assert_array_less(exact * (1 - 1e-6), hi)
    np.testing.assert_array_less(lo, -exact * (1 - 1e-6))
    ratio = hi / exact
    assert np.all(ratio < 1.03), ratio
