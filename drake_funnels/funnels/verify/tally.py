"""Containment statistics of a verification's rollouts (``Tally``): escapes and margins per
family, the deviation reached per funnel interval, and the worst rollouts kept for the
Simulator reruns."""

from __future__ import annotations

import numpy as np

from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.verify.config import FAMILIES
from drake_funnels.funnels.verify.report import WorstCase
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance


class Tally:
    """Accumulates containment statistics over twin batches and keeps the worst rollouts."""

    def __init__(self, funnel: Funnel, times: np.ndarray, nominal: np.ndarray, keep: int):
        self.lo, self.hi = funnel.bounding_box(times)
        self.times = times
        self.nominal = nominal
        self.n = funnel.num_states
        self.keep = keep
        # Sample j lies in interval k[j], and also in k[j] - 1 when on an inner grid time.
        self.k = funnel.interval_index(times)
        self.on_grid = np.isin(times, funnel.times[1:-1]) & (self.k > 0)
        self.ends = (funnel.nominal[self.k], funnel.nominal[self.k + 1])
        self.prev_left = funnel.nominal[np.maximum(self.k - 1, 0)]  # left end of interval k-1
        self.num_intervals = len(funnel.times) - 1
        self.reach_a = np.zeros((self.num_intervals, self.n))  # max |x - nominal(t_k)|
        self.reach_b = np.zeros((self.num_intervals, self.n))  # max |x - nominal(t_k+1)|
        self.rollouts = dict.fromkeys(FAMILIES, 0)
        self.escapes = dict.fromkeys(FAMILIES, 0)
        self.margin = {k: np.full(self.n, np.inf) for k in FAMILIES}
        self.pointwise = np.zeros(self.n)
        self.worst: list[WorstCase] = []
        self.worst_by_family: dict[str, WorstCase] = {}

    def widest_deviation(self) -> np.ndarray:
        """(n,) the largest deviation reached, measured like ``Funnel.deviation_bounds``: per
        interval the smaller of the largest |x - nominal| at either end, then the max over
        intervals. Never above the funnel's deviation bound unless a state escaped."""
        return self.interval_deviation().max(axis=0)

    def interval_deviation(self) -> np.ndarray:
        return np.minimum(self.reach_a, self.reach_b)

    def _add_reach(self, states: np.ndarray) -> None:
        a = np.abs(states - self.ends[0]).max(axis=0)  # (T+1, n)
        b = np.abs(states - self.ends[1]).max(axis=0)
        np.maximum.at(self.reach_a, self.k, a)
        np.maximum.at(self.reach_b, self.k, b)
        g = self.on_grid
        if np.any(g):  # on a grid time t_k the state also belongs to interval k - 1
            prev_a = np.abs(states[:, g] - self.prev_left[g]).max(axis=0)
            np.maximum.at(self.reach_a, self.k[g] - 1, prev_a)
            np.maximum.at(self.reach_b, self.k[g] - 1, a[g])

    def face_margins(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, T+1, n) margins to the upper and to the lower faces."""
        return self.hi - states, states - self.lo

    def add(self, family: str, x0, signal: PiecewiseConstantDisturbance, states) -> None:
        upper, lower = self.face_margins(states)
        margins = np.minimum(upper, lower)  # (N, T+1, n)
        per_dim = margins.min(axis=1)  # (N, n)
        per_roll = per_dim.min(axis=1)  # (N,)
        self.rollouts[family] += len(states)
        self.escapes[family] += int(np.count_nonzero(per_roll < 0))
        self.margin[family] = np.minimum(self.margin[family], per_dim.min(axis=0))
        dev = np.abs(states - self.nominal).max(axis=1).max(axis=0)
        self.pointwise = np.maximum(self.pointwise, dev)
        self._add_reach(states)
        # Candidates for the worst list: the smallest margins of this batch, one per face and
        # time (greedy search candidates differ by one sign and hit the same spot).
        order = np.argsort(per_roll)[: 4 * self.keep + 1]
        for rank, j in enumerate(order):
            flat = int(np.argmin(margins[j]))
            t_index, dim = divmod(flat, self.n)
            side = 1 if upper[j, t_index, dim] <= lower[j, t_index, dim] else -1
            key = (dim, side, t_index)
            family_worst = self.worst_by_family.get(family)
            better_family = rank == 0 and (
                family_worst is None or per_roll[j] < family_worst.margin
            )
            same = [w for w in self.worst if w.key == key]
            enters = len(self.worst) < self.keep or per_roll[j] < self.worst[-1].margin
            improves = not same or per_roll[j] < same[0].margin
            if not (better_family or (enters and improves)):
                continue
            values = signal.values[j if signal.num_rollouts > 1 else 0]
            case = WorstCase(
                family=family,
                margin=float(per_roll[j]),
                dimension=int(dim),
                time=float(self.times[t_index]),
                initial_state=np.array(x0[j]),
                breaks=signal.breaks.copy(),
                values=np.array(values),
                key=key,
            )
            if better_family:
                self.worst_by_family[family] = case
            if enters and improves:
                self.worst = [w for w in self.worst if w.key != key] + [case]
                self.worst.sort(key=lambda w: w.margin)
                del self.worst[self.keep :]

    def worst_cases(self) -> list[WorstCase]:
        cases = list(self.worst)
        for case in self.worst_by_family.values():
            if all(case is not c for c in cases):
                cases.append(case)
        return sorted(cases, key=lambda w: w.margin)
