"""The forest as a Scenario: its decision lattice, a hand-built field whose answer is known, the
hindsight expert on it, observations, and ``c <= C`` over random policies, fields and
disturbance kinds on the batched twin, confirmed in Drake's ``Simulator`` (budget: ~120 s, most
of it the twin's 1/1024 s rollouts and building its numpy dynamics once, ~20 s).

Funnels: the drone's whole-box library (``DroneRobot.whole_box().funnel_library()``: rigorous
interval funnels, ~2 min on 2 cores the first time, cached).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from drake_funnels.learning import policy
from drake_funnels.learning.evaluation import RolloutCostFactory
from drake_funnels.learning.expert import (
    hindsight_values,
    lattice_failures,
    optimal_path_states,
    reachable_states,
)
from drake_funnels.learning.policy_costs import PolicyCostFactory, load_rollout_model
from drake_funnels.planning import planner
from drake_funnels.planning.costs import cost_from_simulator
from drake_funnels.planning.plans import Plan
from drake_funnels.rollouts import disturbances
from drake_funnels.scenarios.base import Scenario
from drake_funnels.scenarios.forest import costs
from drake_funnels.scenarios.forest.camera import render_depth
from drake_funnels.scenarios.forest.field import ForestBatch, ForestConfig
from drake_funnels.scenarios.forest.scenario import ForestScenario, lattice_spacing

SCENARIO = ForestScenario()
LIBRARY = SCENARIO.robot.primitive_library()
NAMES = tuple(p.name for p in LIBRARY)
STRAIGHT = NAMES.index("x+0.0")

#: The hand-built field: a row of cylinders (radius 0.1 m, 0.25 m apart) across the field at
#: y = 5.5 m with one gap centred at x = 0.96 m (12 spacings to the right of the start).
WALL_Y, GAP_X = 5.5, 0.96


@functools.cache
def _funnels():
    return SCENARIO.robot.funnel_library()


@functools.cache
def _evaluator():
    return PolicyCostFactory(SCENARIO)()


def _gap_field() -> ForestBatch:
    xs = np.arange(-4.9, 4.91, 0.25)
    xs = xs[np.abs(xs - GAP_X) > 0.6]
    centres = np.stack([xs, np.full(xs.size, WALL_Y)], -1)
    return ForestBatch.from_obstacles(centres, np.full(xs.size, 0.1), SCENARIO.config)


def _constant_plan(batch: ForestBatch, sequences: np.ndarray) -> Plan:
    """A nominal plan (P, N, K) of fixed primitive sequences (P, K), anchored by the planner's
    rule (each anchor the previous one moved by the primitive's end displacement)."""
    P, K = sequences.shape
    disp = np.array([p.end_displacement[:3] for p in LIBRARY])
    start = SCENARIO.start_poses(batch)
    steps = np.concatenate([np.zeros((P, 1, 3)), np.cumsum(disp[sequences[:, :-1]], 1)], 1)
    anchors = start[None, :, None] + steps[:, None]
    decisions = np.broadcast_to(sequences[:, None], (P, len(batch), K))
    return Plan(decisions, anchors, NAMES, SCENARIO.decision_period)


def test_forest_is_a_scenario():
    assert isinstance(SCENARIO, Scenario)
    assert SCENARIO.num_decisions == 14 and SCENARIO.decision_period == 1.0
    assert SCENARIO.disturbance_box == _funnels().disturbance
    np.testing.assert_array_equal(
        SCENARIO.disturbance_box.half_widths, [0.1, 0.1, 0.1, 0.025, 0.025, 0.025]
    )


def test_decision_lattice():
    batch = SCENARIO.environments([0, 1])
    lattice = SCENARIO.decision_lattice(batch, LIBRARY, 14)
    spacing, shifts, advance = lattice_spacing(LIBRARY)
    assert spacing == pytest.approx(0.08) and advance == pytest.approx(1.0)
    np.testing.assert_array_equal(shifts, [-3, -2, -1, 0, 1, 2, 3])
    # Slots cover the corridor between the walls (inner faces at +-4.9 m), the start in slot l0.
    assert lattice.num_slots == 2 * 61 + 1
    l0 = lattice.start_slots[0]
    np.testing.assert_allclose(lattice.anchors[0, l0], SCENARIO.config.start)
    np.testing.assert_allclose(lattice.anchors[3, l0 + 5], [0.4, 3.0, 2.0])
    assert np.abs(lattice.anchors[..., 0]).max() <= 4.9
    # Reachable states: 6 m + 1 slots at decision m.
    reach = reachable_states(lattice)
    np.testing.assert_array_equal(reach[0].sum(axis=1), 6 * np.arange(14) + 1)


def test_lattice_refuses_primitives_off_the_lattice():
    from drake_funnels.primitives.drone_primitives import DronePrimitiveConfig
    from drake_funnels.robots import drone

    config = DronePrimitiveConfig(lateral_offsets=(-0.1, 0.0, 0.08))
    library = drone.primitive_library(drone.DroneParams(primitives=config))
    with pytest.raises(ValueError, match="whole multiples of one spacing"):
        lattice_spacing(library)


def test_gap_field_known_answer():
    batch = _gap_field()
    funnels = _funnels()
    K = SCENARIO.num_decisions
    # "Always straight" reaches the row at decision 5 (its funnel covers y in [5, 6] and the
    # disc reaches the cylinders' faces at y = 5.4 - 0.3): k = 5.
    straight = _constant_plan(batch, np.full((1, K), STRAIGHT))
    result = SCENARIO.funnel_sequence_cost(straight, batch, funnels)
    assert result.completed[0, 0] == 5
    # Four sharpest right turns (4 x 0.24 = 0.96 m) then straight: through the gap, k = K.
    through = np.full((1, K), STRAIGHT)
    through[0, :4] = NAMES.index("x+0.24")
    assert (
        SCENARIO.funnel_sequence_cost(_constant_plan(batch, through), batch, funnels).completed[
            0, 0
        ]
        == K
    )
    # Random sequences: those that complete the row's primitive pass it inside the gap.
    rng = np.random.default_rng(1)
    sequences = rng.integers(0, 7, (400, K))
    sequences[:200, :5] = rng.integers(4, 7, (200, 5))  # many drift right, towards the gap
    plan = _constant_plan(batch, sequences)
    done = SCENARIO.funnel_sequence_cost(plan, batch, funnels).completed[:, 0]
    past = done > 5
    assert past.sum() >= 5 and (~past).sum() >= 100
    # The nominal x as it crosses the row (y = 5.5 m, half way through primitive 5) keeps the
    # disc (0.3 m) clear of the gap's two cylinders (faces at x = 0.45 m and 1.5 m).
    mid = np.array([p.nominal_state(0.5)[0] for p in LIBRARY])
    x_at_row = plan.anchors[past, 0, 5, 0] + mid[sequences[past, 5]]
    assert np.all((x_at_row > 0.45 + 0.3) & (x_at_row < 1.5 - 0.3))
    # The hindsight expert finds a sequence through the gap: value K from the start slot.
    lattice = SCENARIO.decision_lattice(batch, LIBRARY, K)
    reach = reachable_states(lattice)
    failures = lattice_failures(_evaluator(), batch, lattice, reach)
    comp = planner.composability_matrix(funnels, NAMES)
    first = planner.initial_composability(funnels, NAMES, LIBRARY[0].nominal_state(0.0))
    best, q = hindsight_values(failures, lattice.shifts, comp, first)
    assert best[0, lattice.start_slots[0]] == K
    on = optimal_path_states(q, lattice.shifts, lattice.start_slots)
    row_slots = np.flatnonzero(on[0, 5])
    # Every optimal state at decision 5 is a slot from which some primitive threads the gap.
    assert row_slots.size and np.all(np.abs(lattice.anchors[5, row_slots, 0] - GAP_X) <= 0.25)
    assert not on[0, 5, lattice.start_slots[0]]  # straight ahead is not among them
    # Restricting the failures to the reachable states does not change the expert's answer.
    best_all, _ = hindsight_values(
        lattice_failures(_evaluator(), batch, lattice), lattice.shifts, comp, first
    )
    assert best_all[0, lattice.start_slots[0]] == K


def test_observations_are_depth_images_of_the_poses():
    batch = SCENARIO.environments([3, 4])
    poses = np.array([[[0.0, 0.0, 2.0], [0.4, 2.0, 2.0]], [[0.0, 0.0, 2.0], [0.0, 0.0, 2.0]]])
    obs = SCENARIO.observe(batch, poses, 0.0)
    assert obs.shape == (2, 2, 2500) and obs.min() >= 0 and obs.max() <= 1
    direct = render_depth(batch, np.array([1]), poses[0, 1:], SCENARIO.camera)
    np.testing.assert_array_equal(obs[0, 1], direct.reshape(-1))
    np.testing.assert_array_equal(
        obs[1, 1], render_depth(batch, np.array([1]), poses[1, 1:])[0].reshape(-1)
    )
    assert not np.array_equal(obs[0, 1], obs[1, 1])  # another pose, another image
    with pytest.raises(ValueError, match=r"poses must have shape \(P, N=2, 3\)"):
        SCENARIO.observe(batch, poses[:, :1], 0.0)
    with pytest.raises(ValueError, match="another ForestConfig"):
        SCENARIO.observe(ForestBatch.from_seeds([1], ForestConfig(num_obstacles=3)), poses, 0.0)


def test_remark_1_rollouts_never_exceed_funnel_cost():
    """``c <= C`` on the batched twin: random policies x fields x the disturbance kinds the
    evaluation uses, on cases that are not trivial (most plans end early, some near a
    cylinder); two rollouts confirmed in Drake's Simulator."""
    factory = PolicyCostFactory(SCENARIO)
    rng = np.random.default_rng(5)
    theta = rng.normal(0.0, 0.3, (3, policy.num_parameters(factory.arch)))
    seeds = np.arange(5000, 5012)
    C = _evaluator().costs(theta, seeds)
    assert 0.2 < np.mean(C < 1) and np.mean(C == 0) < 0.5  # neither all crashes nor all clear
    for kind in ("none", "bang_bang", "adversarial"):
        c = RolloutCostFactory(factory, kind, num_signals=1)().costs(theta, seeds)
        assert np.all(c <= C + 1e-12), kind
        assert np.any(c < C) or kind == "adversarial"  # funnels are conservative somewhere
    # Drake's Simulator on two (policy, field) pairs agrees with the twin's k.
    evaluator = _evaluator()
    batch = evaluator.batch(seeds[:2])
    plan = evaluator.plan(theta[:1], batch)
    rollouts = load_rollout_model(SCENARIO.robot)
    w = disturbances.bang_bang(
        1, SCENARIO.disturbance_box.half_widths, 14.0, 0.5, np.random.default_rng(2)
    )
    twin = SCENARIO.rollout_cost(plan, batch, rollouts, w).completed[0, :, 0]
    fails = functools.partial(costs.step_hits, batch=batch)
    for n in range(2):
        k, states = cost_from_simulator(
            plan, LIBRARY, SCENARIO.robot.closed_loop, w, fails, 0, n, step=1.0 / 1024.0
        )
        assert k == twin[n]
        assert states.shape[-1] == 12


def test_expert_dataset_keeps_the_states_it_is_asked_for():
    from drake_funnels.learning.expert import CloneConfig, expert_dataset

    seeds = np.arange(7000, 7006)
    capped = expert_dataset(_evaluator(), seeds, 14, "reachable", 3, seed=0)
    # At most 3 states per field and decision, the start state at decision 0 among them.
    assert capped["obs"].shape[0] <= 3 * 14 * seeds.size
    assert capped["obs"].shape[1] == 2500 and capped["optimal"].shape[1] == 7
    assert np.all(capped["optimal"].any(axis=1))
    full = expert_dataset(_evaluator(), seeds, 14, "reachable")
    assert full["obs"].shape[0] == seeds.size * np.sum(6 * np.arange(14) + 1)
    np.testing.assert_array_equal(capped["oracle_cost"], full["oracle_cost"])
    with pytest.raises(ValueError, match="max_states_per_decision"):
        CloneConfig(max_states_per_decision=0)
    with pytest.raises(ValueError, match="lattice_states"):
        CloneConfig(lattice_states="some")
