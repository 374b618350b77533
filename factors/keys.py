"""Key conventions of the gtsam-mig factors.

Ground points are Point3 variables in a :class:`~gtsam_mig.geodesy.frames.LocalFrame` (ENU metres);
sensor-parameter corrections are Vector variables of length k. Any ``gtsam.Key`` works in the
factor constructors; these helpers give the package's own defaults, ``g<j>`` and ``p<i>``, which a
user's graph can avoid or adopt.
"""

from __future__ import annotations

import gtsam

GROUND_SYMBOL = "g"
PARAMETER_SYMBOL = "p"


def ground_key(j: int) -> int:
    """Key of ground point `j`: ``gtsam.symbol('g', j)``."""
    return gtsam.symbol(GROUND_SYMBOL, j)


def parameter_key(i: int) -> int:
    """Key of image `i`'s sensor-parameter corrections: ``gtsam.symbol('p', i)``."""
    return gtsam.symbol(PARAMETER_SYMBOL, i)
