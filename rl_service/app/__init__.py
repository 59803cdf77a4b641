"""The composition root.

The composition root: the ``navrl`` CLI, fleets under supervisord, preflight checks,
quickstart, trial, probe, the status view and plots, and the benchmarks.

The only code that imports more than one role package (``sim_worker``, ``inference_server``,
``learner``); nothing below it imports it.
"""
