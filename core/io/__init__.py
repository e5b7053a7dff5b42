"""File formats: trial folders, calibrations, volumes, meshes, radiographs, poses."""
