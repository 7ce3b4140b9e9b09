"""Stereo correspondence, triangulation, 3D suture geometry, total strain and its uncertainty."""
