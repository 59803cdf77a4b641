"""The supervised pipeline.

- :mod:`~learner.sft.collect`: oracle (or DAgger-actor) episodes, quality control, shards;
- :mod:`~learner.sft.data` and :mod:`~learner.sft.index`: the expert dataset and its capped
  sampling weights;
- :mod:`~learner.sft.tokenizer_fit`: fitting the RVQ action tokenizer;
- :mod:`~learner.sft.train`: SFT with the unified autoregressive objective, the stop prior;
- :mod:`~learner.sft.dagger`: SFT then DAgger rounds (``navrl sft``).

The imports run ``dagger -> collect, train -> data, index``: no module imports one above it.
"""
