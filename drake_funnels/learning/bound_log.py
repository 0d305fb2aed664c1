"""A JSON-lines log of every PAC-Bayes bound computed on one bound set S.

Each bound computed on S is a chance to be unlucky with probability delta. When k bounds
are computed (other m, other prior checkpoints, other policy seeds) and the best is kept,
the reported one holds at confidence 1 - delta_total only if each was computed at
delta_total / k (a union bound). The log counts them. Keep one log file per bound set and
log a bound *before* computing it.

Certificates computed earlier from the same log used a larger share of delta; to report one
of them next to the k-th, recompute it at delta_total / k.
"""

from __future__ import annotations

import json
import math
import numbers
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from drake_funnels.checks import is_int


@dataclass(frozen=True)
class BoundRecord:
    """The configuration of one bound computed on the bound set."""

    m: int
    """Number of policies drawn from the prior."""
    n: int
    """Number of bound environments N."""
    prior_hash: str
    """Hash of the prior checkpoint the policies were drawn from."""
    policy_seed: int
    """Seed that drew the m policies from the prior."""
    delta_total: float
    """The total delta the caller asked for, shared by all bounds in the log."""
    bound_seeds: tuple[int, int]
    """The bound set's seed range [start, stop)."""
    extra: dict = field(default_factory=dict)
    """Anything else the caller wants recorded (funnel method, objective, ...)."""
    time_unix: float = field(default_factory=time.time)

    def __post_init__(self):
        for name in ("m", "n"):
            v = getattr(self, name)
            if not (is_int(v) and v >= 1):
                raise ValueError(f"BoundRecord.{name} must be an integer >= 1, got {v!r}")
            object.__setattr__(self, name, int(v))
        if not is_int(self.policy_seed):
            raise ValueError(
                f"BoundRecord.policy_seed must be an integer, got {self.policy_seed!r}"
            )
        object.__setattr__(self, "policy_seed", int(self.policy_seed))
        if not isinstance(self.prior_hash, str):
            raise TypeError(f"BoundRecord.prior_hash must be a string, got {self.prior_hash!r}")
        d = self.delta_total
        if isinstance(d, bool) or not isinstance(d, numbers.Real):
            raise TypeError(f"BoundRecord.delta_total must be a real number, got {d!r}")
        if not 0.0 < d < 1.0:  # also refuses NaN
            raise ValueError(f"BoundRecord.delta_total must lie in (0, 1), got {d!r}")
        seeds = self.bound_seeds
        if not (isinstance(seeds, tuple | list) and len(seeds) == 2 and all(map(is_int, seeds))):
            raise ValueError(
                f"BoundRecord.bound_seeds must be a pair of integers (start, stop), got {seeds!r}"
            )
        start, stop = int(seeds[0]), int(seeds[1])
        if not 0 <= start <= stop:
            raise ValueError(f"BoundRecord.bound_seeds must have 0 <= start <= stop, got {seeds!r}")
        if stop - start != self.n:
            raise ValueError(
                f"BoundRecord.n = {self.n} does not match the {stop - start} seeds of "
                f"bound_seeds [{start}, {stop})"
            )
        object.__setattr__(self, "bound_seeds", (start, stop))


class BoundLog:
    """Append-only JSON-lines record of the bounds computed on one bound set S."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def records(self) -> list[BoundRecord]:
        """All bounds logged so far, oldest first."""
        if not self.path.exists():
            return []
        out = []
        with self.path.open() as f:
            for line in f:
                if line.strip():
                    d = json.loads(line)
                    d["bound_seeds"] = tuple(d["bound_seeds"])
                    out.append(BoundRecord(**d))
        return out

    def __len__(self) -> int:
        return len(self.records())

    def append(self, record: BoundRecord) -> int:
        """Logs ``record`` and returns the number of bounds now in the log."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        d = asdict(record)
        d["bound_seeds"] = list(record.bound_seeds)
        with self.path.open("a") as f:
            f.write(json.dumps(d, sort_keys=True) + "\n")
        return len(self)

    def union_delta(self, delta_total: float) -> float:
        """delta per bound = delta_total / k for the k bounds logged so far.

        The bound being computed must already be logged, so k counts it. Refuses an empty
        log, and a log whose bounds asked for another delta_total (a union bound splits one
        total).
        """
        records = self.records()
        if not records:
            raise ValueError(f"no bound logged in {self.path}; log the bound being computed first")
        for r in records:
            if not math.isclose(r.delta_total, delta_total, rel_tol=1e-12, abs_tol=0.0):
                raise ValueError(
                    f"delta_total = {delta_total!r} differs from delta_total = "
                    f"{r.delta_total!r} of a bound already logged in {self.path}; one log "
                    f"splits one total"
                )
        return delta_total / len(records)
