"""Solvers that own their scratch arrays, one package each (built from the model, then stepped)."""
