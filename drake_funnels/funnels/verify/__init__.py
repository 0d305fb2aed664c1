"""Containment verification: try hard to push a closed loop out of its funnel.

A funnel claims that every state reachable from its inlet under every admissible disturbance
lies in its interval boxes. ``verify_funnel`` attacks that claim on the batched twin with
initial states at the inlet's corners, face centres and interior (``inlet``), and with
uniform-random, bang-bang, constant-corner and *adversarial* disturbances (``config`` holds the
budget). The adversarial search (``adversarial``) aims at one funnel face (state dimension i,
side +/-) and target time at a time, starting from the signal worst for the closed loop
linearised along the nominal and refining it by greedy sign flips on the twin.

Every twin sample (step 1/256 s by default) is checked against the interval box holding its
time (at a funnel grid time against both adjacent boxes; ``tally``). The margin of a state in
dimension i is ``min(x_i - lo_i, hi_i - x_i)`` in that dimension's unit (m or rad): negative
means escape. The worst cases are rerun on the real Drake Diagram with ``Simulator``
(``confirm``: fixed-step RK3 at the twin's step, which must agree to ``FIXED_STEP_AGREEMENT``,
1e-9, and Drake's error-controlled RK3, which must agree to ``ERROR_CONTROLLED_AGREEMENT``,
1e-4). ``report`` holds what was found.

Passing is evidence, not proof: the search samples signals on a switch grid and checks states
on the twin's step grid.
"""

from drake_funnels.funnels.verify.adversarial import Linearisation, linearise
from drake_funnels.funnels.verify.config import FAMILIES, VerificationConfig
from drake_funnels.funnels.verify.engine import verify_funnel, verify_problem
from drake_funnels.funnels.verify.inlet import initial_states
from drake_funnels.funnels.verify.report import (
    ERROR_CONTROLLED_AGREEMENT,
    FIXED_STEP_AGREEMENT,
    VerificationReport,
    WorstCase,
)
from drake_funnels.funnels.verify.shrink import shrink_funnel

__all__ = [
    "ERROR_CONTROLLED_AGREEMENT",
    "FAMILIES",
    "FIXED_STEP_AGREEMENT",
    "Linearisation",
    "VerificationConfig",
    "VerificationReport",
    "WorstCase",
    "initial_states",
    "linearise",
    "shrink_funnel",
    "verify_funnel",
    "verify_problem",
]
