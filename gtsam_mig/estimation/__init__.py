"""Estimators: Multi-Image Geopositioning, single-image location, Hourglassing, robust fits and
data snooping, accuracy figures, batch geopositioning and bundle adjustment."""
