"""navrl sim_worker package (filled in by later issues)."""
