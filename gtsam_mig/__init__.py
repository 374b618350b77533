"""gtsam-mig: Multi-Image Geopositioning with honest covariance, as GTSAM factor graphs."""

__version__ = "0.1.0"
