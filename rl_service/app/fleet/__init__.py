"""Fleets of role programs.

:mod:`.programs` is the one writer of role command lines (router, sim-worker, infer-server,
learner) and of a fleet's programs; :mod:`.supervisord` renders, starts, watches and stops
supervisord; :mod:`.keys` holds the fleet key, the run id and the key shim; :mod:`.launch` is
``navrl up`` / ``down`` (and a fleet run to its learner's end); :mod:`.local` runs a fleet as
plain local processes (the benchmarks); :mod:`.preflight` checks the inputs before anything
starts.
"""
