"""Evaluation: run agents on a split, score them with the NAVSIM scorer, and emit the paper's tables and figures.

    agents.py      the agents `cddrive eval` runs (constant velocity, human, PDM-Closed, vocabulary oracle, and
                   trained planners: CdDrive and the ego-status MLP) behind one `Agent.plan(SceneBatch)` interface
    sources.py     where learned agents get their inputs (the feature store) and weights (planner checkpoints)
    loop.py        the planning loop: plan every scene, score with pipelines.pdm, write every output file
    results.py     per-scene results in NAVSIM's CSV layout, the candidates file, the submission pickle
    bootstrap.py   seeded bootstrap intervals over scenes, paired differences, spread over seeds
    tables.py      the paper's tables (v1 Table 1 / v2 Table 2 columns) as CSV, Markdown and LaTeX
    ablate.py      `cddrive ablate`: training and inference variants, Tables 3-5 and the ADE table
    figures.py     BEV scene plots, qualitative panels, per-sub-score bar charts (matplotlib)
    navsim_agent.py  a NAVSIM AbstractAgent wrapping our agents (imported only by NAVSIM's own scripts)
"""
