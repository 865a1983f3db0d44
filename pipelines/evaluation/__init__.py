"""The evaluate stage's parts (the stage itself, `pipelines.stages.evaluate`, orchestrates):

- ``runs``: the evaluated configurations (RunSpec), the experiments' plans, the guidance
  cost mixes;
- ``lookup``: which train artifacts a run scores (matched to the resolved [train]
  configuration, or named in ``evaluate.models``);
- ``tables``: the Markdown tables of ``summary.json`` (also the demo's and benchmarks');
- ``figures``: the stage's figures from its scored runs.
"""
