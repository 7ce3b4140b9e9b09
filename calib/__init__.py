"""Stereo calibration workflow: checkerboard captures -> mrcal camera models + a report."""
