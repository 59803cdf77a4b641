"""The Hugging Face backend.

The Hugging Face backend: Qwen3-VL with the extended vocabulary and LoRA (:mod:`.backend`),
its checkpoints (:mod:`.checkpoint`) and tiny random models for tests (:mod:`.tiny`).
"""
