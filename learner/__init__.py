"""The learner side of navrl, in three rooms with no circle between them.

- :mod:`learner.grpo`: the online GRPO role (the ``navrl learner`` process and its fleet I/O).
- :mod:`learner.sft`: the supervised pipeline (collection, data, tokenizer fit, SFT, DAgger).
- :mod:`learner.eval`: the policy agent, evaluation runs and tables, and pool building.

Imports between the rooms run one way: ``sft`` uses ``eval``'s agent (DAgger's actor) and
``eval`` uses ``grpo``'s pool format (pool building); ``grpo`` imports neither.
:mod:`learner.distributed` (data-parallel ranks) serves both GRPO and SFT, so it sits here,
above the rooms. The task families come from :mod:`rl_service.families`; envs are made by
their Gymnasium ids. Nothing here imports another role package (``sim_worker``,
``inference_server``) or :mod:`rl_service.app` (``tests/test_layout.py`` checks).
"""
