"""2D/3D registration: similarity metrics, optimisers, single-body tracking, MbMBT."""
