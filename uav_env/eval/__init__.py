"""Evaluation: the paper's runs and metrics (``experiments``), planner-vs-policy comparisons
(``evaluate``) and the ``uav-env`` command line (``cli``)."""
