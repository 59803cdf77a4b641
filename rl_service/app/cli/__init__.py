"""The ``navrl`` command line, by command group.

:mod:`.main` is the entry point (``navrl``, ``python -m rl_service.app.cli``) and maps errors
to exit codes; :mod:`.parser` builds the parser (with the shared option groups of
:mod:`.options` and ``navrl bench``'s of :mod:`.bench_options`); the handlers are
:mod:`.offline` (offline stages and one-process tools), :mod:`.fleet` (role processes, ``up`` /
``down`` / ``status``) and :mod:`.bench`; :mod:`.checks` is what is checked before a command
starts.
"""
