"""The supervised pipeline.

The supervised pipeline: oracle collection, expert data and its index, RVQ tokenizer fitting,
SFT training and DAgger rounds.
"""
