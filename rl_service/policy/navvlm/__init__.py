"""The built-in policy.

The built-in policy: the compact NavVLM model (:mod:`.model`) and its safetensors checkpoints
(:mod:`.checkpoint`).
"""
