"""The learner side of navrl, in three rooms with no circle between them.

- :mod:`learner.grpo`: the online GRPO role (the ``navrl learner`` process).
- :mod:`learner.sft`: the supervised pipeline (collection, data, tokenizer fit, SFT, DAgger).
- :mod:`learner.eval`: the policy agent, evaluation tables and pool building.

:mod:`learner.distributed` (data-parallel ranks) serves both GRPO and SFT, so it sits here,
above the rooms. Nothing here imports another role package or :mod:`rl_service.app`.
"""
