"""Runs the pipeline by names: the scenario, the scale and the backend (what the command line
asks for)."""

from __future__ import annotations

import json
from pathlib import Path

from drake_funnels.learning.backends import make_backend
from drake_funnels.pipeline import report
from drake_funnels.pipeline.names import BACKENDS, STAGES, VARIANTS
from drake_funnels.pipeline.stages import Pipeline
from drake_funnels.scenarios.forest.scenario import ForestScenario
from drake_funnels.scenarios.highway.scenario import HighwayScenario

#: The scenarios by name (``names.SCENARIO_NAMES``), each with its default settings.
SCENARIOS: dict[str, type] = {"highway": HighwayScenario, "forest": ForestScenario}


def run_pipeline(
    out: str | Path,
    scenario: str,
    scale: str,
    stages=STAGES,
    variants=VARIANTS,
    force=(),
    backend: str = BACKENDS[0],
    workers: int | None = None,
    progress: bool = True,
    from_scratch: bool = False,
) -> dict:
    """Runs ``stages`` of the :data:`SCENARIOS` scenario ``scenario`` (default settings) at
    ``scale`` in ``out`` with the backend ``backend`` (``workers`` processes); prints the
    status, the timings and the table and returns ``{"status": Pipeline.run's, "summary":
    Pipeline.summary's}``."""
    evaluation_backend = make_backend(backend, workers)
    try:
        pipe = Pipeline(
            out,
            SCENARIOS[scenario](),
            scale,
            evaluation_backend,
            variants,
            progress,
            from_scratch=from_scratch,
        )
        status = pipe.run(stages, force)
    finally:
        evaluation_backend.close()
    summary = pipe.write_summary()
    print(json.dumps({"status": status, "timings_s": pipe.timings}, indent=1))
    print(report.format_table(summary))
    return {"status": status, "summary": summary}
