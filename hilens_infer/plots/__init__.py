"""Figures, one module per area."""
