"""The Hugging Face backend.

The Hugging Face backend: Qwen3-VL with the extended vocabulary and LoRA (:mod:`.backend`),
its added tokens (:mod:`.vocab`), the model's inputs (:mod:`.inputs`), its checkpoints
(:mod:`.checkpoint`) and tiny random models for tests (:mod:`.tiny`).
"""
