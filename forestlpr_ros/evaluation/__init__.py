"""Evaluation under the Wild-Places protocol: ForestLPR and its peers on the same submaps.

- :mod:`~forestlpr_ros.evaluation.metrics`: intra-sequence R@1 / max F1 and inter-sequence
  R@1 / MRR, pure numpy, conventions spelled out in its docstring.
- :mod:`~forestlpr_ros.evaluation.scancontext`: Scan Context (max height) and the paper's
  Scan-Context* (density of the preprocessed cloud), ring-key KD-tree + column-shift re-ranking.
- :mod:`~forestlpr_ros.evaluation.mapclosures_peer`: the PyPI MapClosures library scored under
  the same protocol.
- :mod:`~forestlpr_ros.evaluation.harness`: datasets -> cached per-method outputs -> metrics.
- :mod:`~forestlpr_ros.evaluation.report` / :mod:`~forestlpr_ros.evaluation.plots`: tables
  (Markdown, JSON) and pictures. ``forestlpr evaluate`` is the command line.

Submodules are imported on use (the harness pulls in torch only for the model).
"""
