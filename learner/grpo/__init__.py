"""The online GRPO role.

The online GRPO role: the learner process, fleet I/O, dispatcher, loss, trainer, episode pool,
run state, result validation and trackers.
"""
