"""Evaluation: the policy agent, evaluation tables per task family, and pool building."""
