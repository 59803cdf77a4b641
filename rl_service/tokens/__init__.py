"""The token interface.

The token interface: vocabulary (:mod:`.vocab`), pointing grid (:mod:`.pointing`), RVQ action
codec (:mod:`.rvq`) and the synthetic SE(2) chunks it is benchmarked on (:mod:`.motion`).
"""
