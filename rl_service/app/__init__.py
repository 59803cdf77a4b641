"""The composition root: the ``navrl`` CLI and everything that wires role packages together.

:mod:`.cli` (the parser and its handlers by command group), :mod:`.fleet` (the role
programs' command lines, fleets under supervisord or as local processes, preflight checks),
:mod:`.quickstart`, :mod:`.trial`, :mod:`.probe`, :mod:`.status` (the status view and plots)
and :mod:`.bench` (the benchmarks).

The only code that imports more than one role package (``sim_worker``, ``inference_server``,
``learner``); nothing below it imports it.
"""
