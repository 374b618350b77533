"""The ``gtsam-mig`` command line.

``gtsam-mig testbed``
    MIG on the shipped 1000-image WorldView-1 testbed for n = 10, 100, 1000 (the README's main
    command): point, error vs truth, CE90/LE90, reference variance.
``gtsam-mig locate FILE [--json]``
    MIG of one ground point from a projector log (``HOURMIG`` lines, ``.txt`` or ``.txt.xz``) or
    a gtsam-mig JSON observation document (:mod:`gtsam_mig.io.observation_file`).
``gtsam-mig locate --robust [--loss cauchy] [--threshold K] [--alpha A] FILE``
    Robust MIG with data snooping (:mod:`gtsam_mig.estimation.robust`): the rejected images with their
    statistics, the global test before and after, and the inliers' MIG.
``gtsam-mig locate-many TIE_FILE --images RPC... --out results.csv``
    Batch MIG of every tie point (:mod:`gtsam_mig.estimation.batch`); image ids are the RPC files' names
    without their last extension; CSV, ``.npz`` or Parquet by the suffix of ``--out``.
``gtsam-mig experiment [--quick] [--out DIR] [--workers N] [--scheduler ADDRESS] [--rotate]``
    The paper's subset and self-projected covariance experiments (Figures 1-6) with CSVs and a
    markdown summary (:mod:`gtsam_mig.experiments.settergren2017`).
``gtsam-mig synthetic [--seed N] [--save FILE] [--json]``
    The synthetic 1000-image testbed on physical pushbroom models (:mod:`gtsam_mig.experiments.synthetic`):
    the same table as ``testbed``; ``locate FILE.npz`` runs MIG on a saved one.
``gtsam-mig landsat [--quick] [--json] [--sets N]``
    Levine (1981), Tables 1 and 3-6, next to the paper's numbers (:mod:`gtsam_mig.experiments.levine1981`).
``gtsam-mig landsat-filter CP_FILE [--dem DEM [--geoid GRID]] [--json] [--residuals CSV] [--map PNG]``
    The MSS control-point filter on one scene's control points (:mod:`gtsam_mig.io.control_points`):
    automatic selection, outliers, global test, predicted 90% errors per pixel and worst pixel;
    heights of control points without one from a DEM GeoTIFF or SRTM tile (:meth:`gtsam_mig.geometry.dem.DEM.valid_height_at`).
``gtsam-mig convert FILE OUT.json``
    A projector log as a JSON observation document (what
    :func:`~gtsam_mig.io.observation_file.observation_document` writes).
``gtsam-mig match IMAGE... --out TIES.csv [--dem DEM [--geoid GRID]] [--height-range LOW HIGH]``
    Tie points from GeoTIFFs with RPC tags (:mod:`gtsam_mig.imagery.matching`).
``gtsam-mig bundle IMAGE... --ties TIES.csv [--gcp FILE.gcp] [--dem DEM [--geoid GRID]] --out DIR``
    Robust bundle adjustment of RPC images into adjusted RPC files and reports
    (:mod:`gtsam_mig.imagery.rpc_bundle`).

Geodetic coordinates are printed and returned as longitude, latitude (degrees), ellipsoidal
height (m), the order of pyproj's ``always_xy`` and of the sensors.

One module per command group, each with its parsers beside its commands: :mod:`.testbeds`
(``testbed``, ``synthetic``), :mod:`.locate` (``locate``, ``convert``), :mod:`.experiment`,
:mod:`.batch` (``locate-many``), :mod:`.landsat` (``landsat``, ``landsat-filter``) and
:mod:`.imagery` (``match``, ``bundle``); :mod:`.main` assembles them.
"""

from gtsam_mig.cli.main import main

__all__ = ["main"]
