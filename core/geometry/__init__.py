"""Geometry: rigid transforms, cameras (pinhole, MayaCam), CT volume grids."""
