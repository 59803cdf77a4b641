"""navrl inference_server package (filled in by later issues)."""
