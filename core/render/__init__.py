"""Rendering: digitally reconstructed radiographs (DRR) of CT volumes."""
