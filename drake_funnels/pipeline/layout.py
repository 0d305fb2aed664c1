"""The pipeline's output folder: which files each stage writes and reads, and what resuming
needs.

    OUT/seeds.json                 the scenario, scale and seed plan the folder was made for
    OUT/timings.json               seconds of every stage that ran
    OUT/summary.json               the table (``report.summary``)
    OUT/funnel_library/            funnels: the saved FunnelLibrary ...
    OUT/funnel_library.json        ... and its hash, method, composability, disturbance box
    OUT/<variant>/prior.npz, prior.json, cost_curve.json/.png, expert.npz/.json,
                  prior_checkpoint.pt                          prior
    OUT/<variant>/bound.npz, bound.json, certificate.json, bound_log.jsonl     bound
    OUT/<variant>/evaluation.npz, evaluation.json                               evaluate
    OUT/<variant>/scenes/scenes.json, success.html, failure.html                report

A stage whose outputs all exist is done (the pipeline skips it unless forced); a stage whose
input files neither exist nor come from an earlier stage of the run stops the run before it
starts (:class:`MissingInputError`, naming the files and the stages to run first). Standard
library only.
"""

from __future__ import annotations

import json
from pathlib import Path

from drake_funnels.pipeline.names import STAGES, VARIANTS


class MissingInputError(RuntimeError):
    """A stage's input file is missing: the stage that writes it has not run in this output
    folder (and is not among the stages to run)."""


class OutputLayout:
    """The files of one output folder ``out`` (module docstring)."""

    def __init__(self, out: str | Path):
        self.out = Path(out)

    @property
    def funnel_dir(self) -> Path:
        return self.out / "funnel_library"

    @property
    def record_path(self) -> Path:
        return self.out / "seeds.json"

    def dir(self, variant: str) -> Path:
        return self.out / variant

    def check_record(self, record: dict) -> None:
        """Raises unless the folder is new or was made with ``record`` (scenario, scale and
        seed plan)."""
        if not self.record_path.exists():
            return
        saved = json.loads(self.record_path.read_text())
        if saved != record:
            raise ValueError(
                f"{self.out} was made for scenario {saved.get('scenario')!r} at scale "
                f"{saved.get('scale')!r} with seeds {saved.get('seed_plan')}; use another --out "
                f"for scenario {record.get('scenario')!r} at scale {record.get('scale')!r}"
            )

    def outputs(self, stage: str, variant: str | None) -> list[Path]:
        """The files ``stage`` writes (of ``variant``; None for ``funnels``)."""
        if stage == "funnels":
            return [self.funnel_dir / "library.json", self.out / "funnel_library.json"]
        d = self.dir(variant)
        return {
            "prior": [d / "prior.npz", d / "prior.json", d / "cost_curve.json"],
            "bound": [d / "bound.npz", d / "bound.json", d / "certificate.json"],
            "evaluate": [d / "evaluation.npz", d / "evaluation.json"],
            "report": [d / "scenes" / "scenes.json"],
        }[stage]

    def done(self, stage: str, variant: str | None) -> bool:
        return all(p.exists() for p in self.outputs(stage, variant))

    def inputs(self, stage: str, variant: str | None) -> list[tuple[Path, str]]:
        """The files ``stage`` reads, each with the stage that writes it."""
        if stage == "funnels":
            return []
        d = self.dir(variant)
        files = {
            "prior": [],
            "bound": [(d / "prior.npz", "prior")],
            "evaluate": [(d / "certificate.json", "bound"), (d / "bound.npz", "bound")],
            "report": [(d / "certificate.json", "bound"), (d / "bound.npz", "bound")],
        }[stage]
        # The ablation plans over zero-width boxes: it reads no funnel library.
        if variant == "funnels":
            files.append((self.funnel_dir / "library.json", "funnels"))
        return files

    def missing_inputs(
        self, stage: str, variant: str | None, stages=STAGES
    ) -> list[tuple[Path, str]]:
        """The files ``stage`` needs, directly or through the stages that write them, that
        neither exist nor are written by one of ``stages``, each with the stage that writes
        it (those ``stage`` reads first)."""
        inputs = self.inputs(stage, variant)
        missing = [(path, w) for path, w in inputs if not path.exists() and w not in stages]
        for _, writer in list(missing):
            writer_variant = None if writer == "funnels" else variant
            missing += self.missing_inputs(writer, writer_variant, stages)
        return list(dict.fromkeys(missing))

    def check_inputs(self, stages=STAGES, variants=VARIANTS) -> None:
        """Raises :class:`MissingInputError` if a stage of ``stages`` would read a file that
        neither exists nor is written by an earlier stage of ``stages``."""
        for stage in STAGES:
            if stage not in stages:
                continue
            for variant in [None] if stage == "funnels" else variants:
                missing = self.missing_inputs(stage, variant, stages)
                if not missing:
                    continue
                files = ", ".join(str(path) for path, _ in missing)
                writers = " ".join(s for s in STAGES if s in {w for _, w in missing})
                of = "" if variant is None else f" of variant {variant!r}"
                raise MissingInputError(
                    f"stage {stage!r}{of} needs {files}: run --stages {writers} first "
                    "(or omit --stages to run all)"
                )
