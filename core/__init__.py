"""kneetrack core: pure computation and file formats (no Qt, no VTK)."""
