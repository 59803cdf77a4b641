"""Performance benchmarks behind ``navrl bench ...``; each returns a JSON-ready dict.

:mod:`.sim` (simulator steps), :mod:`.infer` and :mod:`.infer_hf` (inference),
:mod:`.rvq` (the action tokenizer's error), :mod:`.e2e` (the fleet over zenoh against a
vector-env baseline) and :mod:`.learn` (a known-answer GRPO run against a placebo). The fleets
they start take their command lines from :mod:`rl_service.app.fleet.programs`.
"""
