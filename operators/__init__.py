"""Operators: one per module, each a thin adapter around pure functions."""
