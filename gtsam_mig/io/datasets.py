"""The data shipped inside the package: the authors' reference MIG testbed.

``data/hourmig.txt.xz`` (1000 images) and ``data/hourmig10.txt`` (10 images) are the projector
logs published with Settergren & Merickel (2017); provenance in ``data/SOURCE.md``.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from gtsam_mig.io.projector_log import ProjectorLog, read_projector_log
from gtsam_mig.plumbing.errors import InputError

#: Truth ground point of the testbed, UTM 11N easting, northing, ellipsoidal height (data README).
REFERENCE_TRUTH = np.array([455000.0, 3984000.0, 1700.0])
#: MIG error vs truth with all 1000 images (Settergren & Merickel 2017, sec 2.3 and Fig. 2), m.
PAPER_ERROR_N1000 = np.array([-0.0049, -0.0330, 0.0378])
#: The authors' predicted CE90 / LE90 at n = 1000 (Fig. 3 of the paper), m.
PAPER_CE90_N1000 = 0.19
PAPER_LE90_N1000 = 0.28
#: Real WorldView-1 images the testbed perturbs 100 times each.
N_BASE_IMAGES = 10
N_PERTURBATIONS = 100


def data_path(name: str) -> Path:
    """Path of a file shipped in ``gtsam_mig/data``."""
    path = Path(str(resources.files("gtsam_mig") / "data" / name))
    if not path.exists():
        raise InputError(f"no shipped data file {name!r}")
    return path


@lru_cache(maxsize=1)
def reference_testbed() -> ProjectorLog:
    """The 1000-image testbed (10 real WorldView-1 models x 100 perturbations)."""
    return read_projector_log(data_path("hourmig.txt.xz"))


@lru_cache(maxsize=1)
def reference_log10() -> ProjectorLog:
    """The 10-image log (ERROR00 of each real image) with the producing program's own result."""
    return read_projector_log(data_path("hourmig10.txt"))


def balanced_subset(n: int) -> np.ndarray:
    """Indices of n testbed images, n / 10 perturbations of each real image (n a multiple of 10).

    The 1000-image log lists image 100 b + k as perturbation k of real image b.
    """
    if n % N_BASE_IMAGES or not 0 < n <= N_BASE_IMAGES * N_PERTURBATIONS:
        raise InputError(f"n must be a multiple of {N_BASE_IMAGES} in 10..1000, got {n}")
    per_base = n // N_BASE_IMAGES
    return (np.arange(N_BASE_IMAGES)[:, None] * N_PERTURBATIONS + np.arange(per_base)[None, :]).ravel()


#: The real WorldView-1 ISD files shipped with the package.
WORLDVIEW1_FILES = ("sensors/wv1_2017_belgium.xml", "sensors/wv1_2012_india.xml")
#: The Pleiades-1A triplet over Marseille (s2p test data): three DIMAP RPC files.
PLEIADES_TRIPLET = tuple(f"sensors/pleiades_triplet/rpc_0{k}.xml" for k in (1, 2, 3))
