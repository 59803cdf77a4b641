"""The online GRPO role: the ``navrl learner`` process.

- :mod:`~learner.grpo.process`: the iteration loop (draw, roll out, update, publish,
  checkpoint);
- :mod:`~learner.grpo.resume`: where a start resumes (epoch, state, sampler, trainer) and the
  state a checkpoint keeps;
- :mod:`~learner.grpo.fleet`: fleet I/O (memberships, subscriptions, result intake,
  publishing weights and status);
- :mod:`~learner.grpo.dispatcher`: jobs to workers by scene hash, re-dispatch, quarantine;
- :mod:`~learner.grpo.loss` and :mod:`~learner.grpo.trainer`: the clipped surrogate with KL
  and the update;
- :mod:`~learner.grpo.pool`: the difficulty-binned episode pool and its sampler;
- :mod:`~learner.grpo.runstate`: the run folder (checkpoints, state, metrics);
- :mod:`~learner.grpo.validate`: checks of rollout results;
- :mod:`~learner.grpo.trackers`: TensorBoard and other metric sinks.
"""
