"""The adversarial search: disturbances and initial states chosen to push the closed loop out
through one funnel face at a time.

Targets per face (state dimension i, side +/-): the time where the face is farthest from the
nominal (what tightness measures), the funnel's end (the outlet, which composition relies on),
then the times with the smallest slack that the linearisation predicts. Each start is the
bang-bang signal that is worst for the closed loop linearised along the nominal (the sign of
B' lambda with lambda the adjoint of the state transition to the target time, and the inlet
point lambda(0) points to), refined by batched greedy sign flips on the twin (every single flip
of one disturbance component on one switch period, and of each initial coordinate of a box
inlet, evaluated in one twin call per round) to minimise the face's margin in a window around
the target.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.sets import Box
from drake_funnels.funnels.verify.config import VerificationConfig
from drake_funnels.funnels.verify.inlet import inlet_center, inlet_extreme, inlet_support
from drake_funnels.funnels.verify.tally import Tally
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts import disturbances
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.rollouts.twin import simulate_batch
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics


@dataclass
class Linearisation:
    """The closed loop linearised along a nominal rollout, discretised on the twin's steps:
    dx_{k+1} = Phi_k dx_k + Gamma_k dw_k."""

    states: np.ndarray  # (T+1, n) nominal rollout (from the inlet centre, w = 0)
    phi: np.ndarray  # (T, n, n)
    gamma: np.ndarray  # (T, n, d)


def linearise(
    dynamics: ClosedLoopDynamics,
    primitive: MotionPrimitive,
    x0: np.ndarray,
    duration: float,
    step: float,
    eps: float = 1e-6,
) -> Linearisation:
    """Central finite differences of the twin's vector field along the rollout from x0 with
    w = 0, at every step's start time; Phi = expm(A h), Gamma = h (I + A h/2 + A^2 h^2/6) B."""
    n, d = dynamics.num_states, dynamics.num_disturbances
    nominal = simulate_batch(
        dynamics,
        primitive.reference,
        x0[None],
        disturbances.zero(1, d, duration),
        duration,
        step=step,
    )
    xs = nominal.states[0]
    t = nominal.times[:-1]
    num = len(t)
    refs = primitive.reference(t) if dynamics.num_reference else None
    f = dynamics.numpy_function()

    def jac(perturb_x: bool, m: int) -> np.ndarray:
        e = eps * np.eye(m)
        pert = np.concatenate([e, -e])  # (2m, m)
        x = np.repeat(xs[:-1, None, :], 2 * m, axis=1)
        w = np.zeros((num, 2 * m, d))
        if perturb_x:
            x = x + pert[None]
        else:
            w = w + pert[None]
        r = None if refs is None else np.repeat(refs[:, None, :], 2 * m, axis=1)
        out = f(
            x.reshape(-1, n), w.reshape(-1, d), None if r is None else r.reshape(num * 2 * m, -1)
        )
        out = out.reshape(num, 2 * m, n)
        return np.transpose((out[:, :m] - out[:, m:]) / (2 * eps), (0, 2, 1))  # (T, n, m)

    a = jac(True, n)
    b = jac(False, d)
    ah = a * step
    phi = scipy.linalg.expm(ah)
    eye = np.eye(n)
    series = eye + ah / 2 + ah @ ah / 6
    gamma = step * series @ b
    return Linearisation(states=xs, phi=phi, gamma=gamma)


def _sensitivities(lin: Linearisation, targets: np.ndarray, steps_per_segment: int):
    """For every target step j: G (J, S, n, d) = d x_j / d w_s (w_s the disturbance held on
    switch segment s) and P (J, n, n) = d x_j / d x_0, of the discretised linearisation."""
    num, n, d = lin.gamma.shape
    num_seg = int(np.ceil(num / steps_per_segment))
    m = np.broadcast_to(np.eye(n), (len(targets), n, n)).copy()
    g = np.zeros((len(targets), num_seg, n, d))
    for k in range(num - 1, -1, -1):
        active = targets > k
        if not np.any(active):
            continue
        s = k // steps_per_segment
        g[active, s] += m[active] @ lin.gamma[k]
        m[active] = m[active] @ lin.phi[k]
    return g, m


def _pick_targets(
    margins: np.ndarray, times: np.ndarray, count: int, separation: float, chosen=()
) -> list[int]:
    """Indices of the ``count`` smallest margins at least ``separation`` apart in time,
    after the ones already ``chosen``."""
    chosen = [int(c) for c in chosen][:count]
    for j in np.argsort(margins):
        if len(chosen) >= count:
            break
        if all(abs(times[j] - times[c]) >= separation - 1e-12 for c in chosen):
            chosen.append(int(j))
    return chosen


@dataclass
class _Starts:
    """Adversarial starts, one per funnel face and target time; the greedy search refines
    ``x0`` and ``signs`` in place."""

    x0: np.ndarray  # (R, n) initial states
    signs: np.ndarray  # (R, S, d) disturbance signs (+-1) per switch segment and component
    faces: list[tuple[int, float]]  # (state dimension, side: +1 upper face, -1 lower face)
    targets: list[int]  # target time, an index into the twin's sample times


def adversarial_search(
    funnel: Funnel,
    primitive: MotionPrimitive,
    dynamics: ClosedLoopDynamics,
    bound: np.ndarray,
    config: VerificationConfig,
    tally: Tally,
    simulate,
) -> None:
    """Linear adjoint starts per face and target time, then batched greedy sign flips; every
    rollout goes into ``tally`` as family "adversarial". ``simulate(x0 (M, n), signal)``
    returns the twin's states (M, T+1, n) on ``tally.times``."""
    if config.num_targets == 0:
        return
    step = config.step
    lin = linearise(dynamics, primitive, inlet_center(funnel.inlet), funnel.duration, step)
    starts = _adjoint_starts(funnel, lin, bound, config, tally)
    breaks = config.switch_period * np.arange(starts.signs.shape[1] + 1)
    # Each start minimises its face's margin over a window around its target time.
    half = int(round(0.5 * config.target_separation / step))
    windows = [(max(j - half, 0), j + half + 1) for j in starts.targets]
    # Only segments that can act before the window closes are worth flipping.
    live = [
        np.flatnonzero(breaks[:-1] < tally.times[min(b, len(tally.times)) - 1]) for _, b in windows
    ]
    _greedy_flips(starts, breaks, windows, live, funnel, bound, config, tally, simulate)


def _adjoint_starts(
    funnel: Funnel,
    lin: Linearisation,
    bound: np.ndarray,
    config: VerificationConfig,
    tally: Tally,
) -> _Starts:
    """Per face, the target times (where the face is farthest from the nominal, which is what
    tightness measures; the funnel's end, its outlet; then the smallest slack the linearisation
    predicts relative to that distance), and per target the bang-bang signal and inlet point
    worst for the linearised closed loop."""
    per_seg = int(round(config.switch_period / config.step))
    targets = np.arange(1, len(lin.states))
    g, p0 = _sensitivities(lin, targets, per_seg)
    # Linear prediction of the largest excursion along +-e_i at each target.
    spread = np.einsum("jsid,d->ji", np.abs(g), bound) + inlet_support(funnel.inlet, p0)
    centre = lin.states[targets]
    pred_margin_hi = tally.hi[targets] - (centre + spread)
    pred_margin_lo = (centre - spread) - tally.lo[targets]
    t_targets = tally.times[targets]
    starts_x0, starts_signs, starts_face, starts_target = [], [], [], []
    for i in range(funnel.num_states):
        for side, pred in ((1.0, pred_margin_hi[:, i]), (-1.0, pred_margin_lo[:, i])):
            face = side * ((tally.hi if side > 0 else tally.lo)[targets, i] - centre[:, i])
            relative = pred / np.maximum(face, 1e-12)
            chosen = _pick_targets(
                relative,
                t_targets,
                config.num_targets,
                config.target_separation,
                chosen=list(dict.fromkeys([int(np.argmax(face)), len(targets) - 1])),
            )
            for j in chosen:
                lam_w = side * g[j, :, i, :]  # (S, d): worst sign = sign(B' lambda) per segment
                signs = np.where(lam_w >= 0, 1.0, -1.0)
                last = np.flatnonzero(np.any(lam_w != 0, axis=1))
                if len(last):  # after the target time keep pushing the same way
                    signs[last[-1] + 1 :] = signs[last[-1]]
                starts_signs.append(signs)
                starts_x0.append(inlet_extreme(funnel.inlet, side * p0[j, i])[0])
                starts_face.append((i, side))
                starts_target.append(targets[j])
    return _Starts(np.array(starts_x0), np.array(starts_signs), starts_face, starts_target)


def _greedy_flips(
    starts: _Starts,
    breaks: np.ndarray,
    windows: list[tuple[int, int]],
    live: list[np.ndarray],
    funnel: Funnel,
    bound: np.ndarray,
    config: VerificationConfig,
    tally: Tally,
    simulate,
) -> None:
    """Round 0 rolls out the starts; each later round rolls out every single flip of each
    still-improving start (``_neighbours``) in one twin call and keeps a start's best one, and
    a start that did not improve drops out."""
    x0, signs = starts.x0, starts.signs
    current = np.full(len(x0), np.inf)
    active = np.ones(len(x0), dtype=bool)
    for round_ in range(config.adversarial_rounds + 1):
        rows = np.flatnonzero(active)
        if len(rows) == 0:
            break
        cand_x0, cand_signs, owner = [], [], []
        for r in rows:
            if round_ == 0:
                rx0, rsg = x0[r][None], signs[r][None]
            else:
                rx0, rsg = _neighbours(x0[r], signs[r], live[r], funnel.inlet)
            cand_x0.append(rx0)
            cand_signs.append(rsg)
            owner.append(np.full(len(rx0), r))
        cx0 = np.concatenate(cand_x0)
        csg = np.concatenate(cand_signs)
        own = np.concatenate(owner)
        signal = PiecewiseConstantDisturbance(breaks, csg * bound)
        states = simulate(cx0, signal)
        tally.add("adversarial", cx0, signal, states)
        obj = _face_objective(tally, states, own, starts.faces, windows)
        for r in rows:
            mine = np.flatnonzero(own == r)
            best = mine[np.argmin(obj[mine])]
            if obj[best] < current[r] - 1e-12:
                current[r] = obj[best]
                x0[r] = cx0[best]
                signs[r] = csg[best]
            elif round_ > 0:
                active[r] = False


def _neighbours(x0: np.ndarray, signs: np.ndarray, live: np.ndarray, inlet):
    """The candidates one flip away from a start (x0 (n,), signs (S, d)): each disturbance
    component flipped on one live segment, then (box inlet) each initial coordinate moved to
    the inlet's opposite face. Returns their initial states (C, n) and signs (C, S, d)."""
    d = signs.shape[1]
    which = (live[:, None] * d + np.arange(d)).ravel()  # flat (segment, comp)
    flips = np.repeat(signs[None], len(which), axis=0)
    flat = flips.reshape(len(flips), -1)
    flat[np.arange(len(flips)), which] *= -1
    rx0, rsg = np.repeat(x0[None], len(flips), axis=0), flips
    if isinstance(inlet, Box):  # move one initial coordinate to the opposite face of the inlet
        n = len(x0)
        mirrored = np.repeat(x0[None], n, axis=0)
        idx = np.arange(n)
        lo, hi = inlet.lo, inlet.hi
        at_hi = np.abs(mirrored[idx, idx] - hi) < np.abs(mirrored[idx, idx] - lo)
        mirrored[idx, idx] = np.where(at_hi, lo, hi)
        rx0 = np.concatenate([rx0, mirrored])
        rsg = np.concatenate([rsg, np.repeat(signs[None], n, axis=0)])
    return rx0, rsg


def _face_objective(
    tally: Tally,
    states: np.ndarray,
    owners: np.ndarray,
    faces: list[tuple[int, float]],
    windows: list[tuple[int, int]],
) -> np.ndarray:
    """(N,): each rollout's smallest margin to its owner start's face within that start's
    window."""
    upper, lower = tally.face_margins(states)
    out = np.empty(len(states))
    for r, o in enumerate(owners):
        i, side = faces[o]
        a, b = windows[o]
        out[r] = (upper if side > 0 else lower)[r, a:b, i].min()
    return out
