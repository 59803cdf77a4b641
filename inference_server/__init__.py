"""The inference server role.

The inference server role: a batching queue across workers, the per-episode frame cache,
weight hot-swap between batches (:mod:`.service`), and the server process (:mod:`.server`).
"""
