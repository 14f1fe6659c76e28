"""Facet plane identification on paramedian-sagittal sweeps (seed ch. 6.2.3, 6.2.8, 6.3.3)."""
