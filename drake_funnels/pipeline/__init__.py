"""The pipeline: funnels -> prior -> bound -> evaluate -> report (paper Sec. VI-A, Table I), on any
scenario (``drake_funnels.scenarios.base.Scenario``).

    drake-funnels pipeline --scenario highway --scale small --out out/demo

- ``names``: the stages, variants, scales, backends and scenarios by name (standard library
  only: the command line's ``--help`` reads them);
- ``layout``: the files each stage writes and reads in the output folder, and what a stage
  whose inputs are missing needs first;
- ``scales``: the sizes of a run (``tiny``, ``small``, ``paper``);
- ``stages``: the stages themselves (``Pipeline``);
- ``runner``: a run by names (``run_pipeline``; the scenarios by name, ``SCENARIOS``);
- ``report``: the summary table and the JSON writer;
- ``command``: the command line (``drake-funnels pipeline``).
"""
