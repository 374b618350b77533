"""Batch multi-image geopositioning: many ground points, each with its own images, solved together.

Every point is the MIG problem of :func:`gtsam_mig.estimation.mig.geoposition` (Settergren & Merickel
2017, sec 2.1-2.2), and the batch solves it the same way -- from a start of its own (the
least-squares intersection of the rays, each from one image-to-ground at the middle height and
the null vector of its ground partials there, in one compiled loop; the per-point route starts
at the Hourglass point of rays through two heights for four or more images, sec 3, which costs
the batch a fifth of its time and ends at the same solution, 1e-8 m), the same
damped Gauss-Newton iteration in the ENU frame of the start, the same convergence test, the
covariance C^g = (B' W B)^-1 (eq 6) in the ENU frame of the solution -- but with numpy over all
points at once instead of one GTSAM graph per point:

* the observations are a flat (ragged) table, one row per (point, image) measurement;
* each sensor is evaluated once per iteration for all the rows it sees (vectorised ``project``);
* the 3x3 normal equations B' W B Delta = B' W f (eq 4) of all points are solved by one
  vectorised closed-form Cholesky factorisation;
* frames, CE90/LE90, reference variances and data-snooping statistics are arrays too;
* with numba installed (the ``fast`` extra) the per-row and per-point loops run compiled
  (:mod:`.kernels`), else as numpy passes;
* the covariance is taken from the last linearisation, moved to the reported point to first
  order, not from one more sensor evaluation.

Points are processed in chunks of ``chunk_size`` (the memory bound, and the unit of work that
:mod:`gtsam_mig.plumbing.distributed` sends to Dask workers). A point that cannot be geopositioned -- one
image, a NaN measurement, parallel rays, a sensor that fails on it -- gets a status and a message
of its own; the rest of the batch goes on. Results are structured numpy arrays
(:data:`POINT_DTYPE`, :data:`OBSERVATION_DTYPE`) in a :class:`BatchResult`.

The modules, in the order data flows through them: :mod:`.inputs` (the observation table),
:mod:`.solve` (chunks, the driver, Dask, rounds of rejection), :mod:`.chunk` (the iteration
of one chunk), :mod:`.closed_form` and :mod:`.kernels` (its 3x3 algebra and its compiled
loops) and :mod:`.results` (the structured arrays). This package's names below are its public face.
"""

from gtsam_mig.estimation.batch.chunk import BatchSettings, Chunk, solve_chunk
from gtsam_mig.estimation.batch.inputs import BatchObservations
from gtsam_mig.estimation.batch.results import INITIAL_METHODS, OBSERVATION_DTYPE, POINT_DTYPE, BatchResult
from gtsam_mig.estimation.batch.solve import DEFAULT_CHUNK_SIZE, chunks, geoposition_many

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "INITIAL_METHODS",
    "OBSERVATION_DTYPE",
    "POINT_DTYPE",
    "BatchObservations",
    "BatchResult",
    "BatchSettings",
    "Chunk",
    "chunks",
    "geoposition_many",
    "solve_chunk",
]
