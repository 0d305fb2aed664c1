"""The pipeline's names: stages, variants, scales, backends and scenarios.

Standard library only: the command line offers them as choices without importing Drake or
torch, so ``drake-funnels pipeline --help`` answers at once.
"""

from __future__ import annotations

#: The stages, in the order they run; each reads the files of the ones before.
STAGES = ("funnels", "prior", "bound", "evaluate", "report")
#: ``funnels``: the method; ``nominal``: the paper's ablation (zero-width funnels).
VARIANTS = ("funnels", "nominal")
#: The sizes of ``scales.SCALES``.
SCALE_NAMES = ("tiny", "small", "paper")
#: Where policies are evaluated (``learning.backends.make_backend``).
BACKENDS = ("process", "inprocess", "ray")
#: The scenarios of ``runner.SCENARIOS``.
SCENARIO_NAMES = ("highway", "forest")
