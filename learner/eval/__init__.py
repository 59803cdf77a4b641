"""Evaluation.

- :mod:`~learner.eval.agent`: a policy acting in an env (evaluation, DAgger's actor);
- :mod:`~learner.eval.evaluate`: evaluation runs, per task family, in-process or one process
  per family;
- :mod:`~learner.eval.tables`: the records as the paper's tables, one per family of
  :mod:`rl_service.families` (a generic one for a family without its own);
- :mod:`~learner.eval.stats`: scene-clustered standard errors of means and of paired
  differences between two evaluations on the same rows (episode, sample);
- :mod:`~learner.eval.poolbuild`: building the difficulty-binned pool from a checkpoint, its
  part files in :mod:`~learner.eval.poolparts`.
"""
