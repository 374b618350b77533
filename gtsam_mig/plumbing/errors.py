"""The one exception hierarchy of gtsam-mig.

Every failure the package detects raises a subclass of :class:`MigError`, so a caller can
catch them all at once or pick the specific case. Input problems also derive from
:class:`ValueError` so that generic callers keep working.

::

    MigError
    ├── InputError (ValueError)
    │   ├── ShapeError                 wrong array shape
    │   ├── NonFiniteError             NaN or inf in an input
    │   ├── CovarianceError            covariance not symmetric positive (semi)definite
    │   └── UnknownAccuracyError       an image's error model is unknown (RPC ERR_BIAS = -1)
    ├── GeometryError
    │   ├── TooFewImagesError          fewer images (rays, control points) than the problem needs
    │   ├── DegenerateGeometryError    (near-)parallel rays, singular normal matrix
    │   └── GaugeError                 a bundle adjustment whose datum is free (by rank)
    ├── ConvergenceError               an iteration did not converge
    ├── OutsideImageError              a ground point does not project into the image
    ├── MatchingError                  feature matching found no (or too few) tie points
    └── FileFormatError (ValueError)   malformed or truncated input file
"""

from __future__ import annotations

from pathlib import Path


class MigError(Exception):
    """Base class of every error raised by gtsam-mig."""


class InputError(MigError, ValueError):
    """An argument has the wrong type, shape or value."""


class ShapeError(InputError):
    """An array does not have the shape the function needs."""


class NonFiniteError(InputError):
    """An array holds NaN or infinite values."""


class CovarianceError(InputError):
    """A covariance (or weight) matrix is not symmetric positive (semi)definite."""


class UnknownAccuracyError(InputError):
    """An image's accuracy is unknown (e.g. RPC00B ERR_BIAS = -1) and no assumption was given."""


class GeometryError(MigError):
    """The observations cannot determine the unknowns."""


class TooFewImagesError(GeometryError):
    """Fewer images, rays or control points than the estimate needs."""


class DegenerateGeometryError(GeometryError):
    """The normal matrix is (nearly) singular, e.g. the rays are (nearly) parallel."""


class GaugeError(GeometryError):
    """The datum of a bundle adjustment is free: too few control points and priors to fix it."""


class ConvergenceError(MigError):
    """An iterative computation stopped without meeting its convergence test."""


class OutsideImageError(MigError):
    """A ground point projects outside the image, or lies behind the sensor."""


class MatchingError(MigError):
    """Feature matching found no tie points (no overlap, no texture, or a wrong height range)."""


class FileFormatError(MigError, ValueError):
    """An input file is malformed, truncated or of an unknown format.

    Parameters
    ----------
    message : str
        What is wrong.
    path : str or Path, optional
        The file.
    line : int, optional
        1-based line number where the problem was found.
    """

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        where = ""
        if self.path is not None:
            where = self.path + (f":{line}" if line is not None else "") + ": "
        elif line is not None:
            where = f"line {line}: "
        super().__init__(where + message)
