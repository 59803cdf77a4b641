"""What every navrl process runs on: child processes, their progress, start lines, files.

:mod:`.child` runs a child process from a function spec (a dotted function path and
JSON-able keyword arguments, read on stdin: ``python -m rl_service.runtime.child``);
:mod:`.parallel` runs one such child per task family, ``workers`` at a time
(:func:`~rl_service.runtime.parallel.run_per_task`); :mod:`.progress` carries each child's
progress to its parent and draws the parent's board of lines; :mod:`.startlog` writes the one
start line each process logs; :mod:`.atomic` replaces files and folders so that a kill
leaves the old one or the new.
"""
