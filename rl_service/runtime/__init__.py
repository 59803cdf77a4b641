"""What every navrl process runs on.

What every process of navrl runs on: progress lines, child processes started from a
function spec (:mod:`.parallel`), and the one start line each process logs (:mod:`.startlog`).
"""
