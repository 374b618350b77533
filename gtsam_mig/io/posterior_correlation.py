"""The adjusted images' full posterior, as a correlation document beside their RPCs.

An adjusted RPC file carries its image's posterior accuracy as ERR_BIAS, one number
(:mod:`gtsam_mig.io.bundle_outputs`). What no RPC file can carry is the rest of the posterior:
the anisotropy of each image's bias covariance and the *correlation* between the images'
errors. After a bundle adjustment the images share errors the tie points cannot see (the
block's datum), so a point located with the adjusted RPCs as independent images reports an
accuracy the block does not have (0.72x the bundle's CE90 on the Pleiades triplet; README "RPC
images and bundle adjustment"). :func:`posterior_correlation` writes that posterior as a
gtsam-mig correlation document (:mod:`gtsam_mig.io.correlation_spec`, model ``blocks``) for
``gtsam-mig locate-many --correlation``, which then reproduces the bundle's own point accuracy
(tests/test_bundle_correlation_cli.py).

The blocks are in the parameters a reader of an adjusted RPC builds, each image's image-space
bias b_i (px; :class:`~gtsam_mig.sensors.rpc_error.BiasedRPCModel`): ``covariances`` holds each
image's posterior S_ii = cov(b_i), replacing the reader's ERR_BIAS^2 B_h B_h' (the reader applies
them: :func:`~gtsam_mig.io.correlation_spec.replaced_covariances`), and ``cross_covariances``
S_ij = cov(b_i, b_j): the first two rows and columns of C_cc[i, j], the inverse of the reduced
camera system (an RPC image's displacement at its centre is its bias, also under the affine model).

Images are named as a reader names the written files: ``<image>`` for a raster input (its
``<image>.vrt``), ``<image>_rpc`` otherwise (``<image>_rpc.txt``). Only adjusted RPC images are
in the document: a fixed image was not adjusted (its error is not part of the posterior), and a
physical (ISD) image's parameters are not a bias (its ISD carries its own posterior). On the
banded route the posterior holds C_cc only between images within its band (sharing points); the
other pairs are then left out (taken as uncorrelated), and the document is written only if that
joint is still a covariance. The posterior is conditioned on the adjustment's tie points:
locating one of them again uses its measurements twice (on the triplet that changes CE90 by
1e-5 relative).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gtsam_mig.geometry.correlation import JointParameterCovariance
from gtsam_mig.imagery.rpc_bundle import AdjustmentResult
from gtsam_mig.io.correlation_spec import FORMAT_NAME, FORMAT_VERSION
from gtsam_mig.plumbing.errors import CovarianceError
from gtsam_mig.sensors.rpc_error import BiasedRPCModel

#: The document's file name in the bundle's output folder.
FILE_NAME = "posterior_correlation.json"


def reader_id(image_id: str, raster: bool) -> str:
    """The id a reader (``load_images``: the file name up to its first dot) gives the adjusted file."""
    return image_id if raster else f"{image_id}_rpc"


def posterior_correlation(result: AdjustmentResult) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """The correlation document of `result`'s adjusted RPC images (module docstring) and a report
    for summary.json: which images it covers, how many pairs, and why it is absent when it is
    (then None, report)."""
    setup, solution = result.setup, result.solution
    members = [i for i, model in enumerate(setup.models) if isinstance(model, BiasedRPCModel) and model.n_parameters]
    report: dict[str, Any] = {"file": None, "images": [], "pairs": 0, "pairs_uncorrelated": 0}
    if len(members) < 2:
        report["reason"] = "fewer than two adjusted RPC images: nothing to correlate"
        return None, report
    ids = [reader_id(setup.images[i].image_id, bool(setup.images[i].raster and setup.images[i].size is not None))
           for i in members]
    own = [result.images[i].shift_covariance_px for i in members]
    cross, uncorrelated = {}, 0
    for a in range(len(members)):
        for b in range(a + 1, len(members)):
            try:
                cross[(ids[a], ids[b])] = solution.parameter_pair_covariance(members[a], members[b])[:2, :2]
            except CovarianceError:  # outside the banded route's band
                uncorrelated += 1
    report.update(images=ids, pairs=len(cross), pairs_uncorrelated=uncorrelated)
    try:
        JointParameterCovariance.from_blocks(own, cross, ids)
    except CovarianceError as exc:
        report["reason"] = (f"with the {uncorrelated} image pairs outside the banded route's band taken as "
                            f"uncorrelated the joint is not a covariance ({exc})")
        return None, report
    document = {
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "model": "blocks",
        "covariances": [{"image": name, "matrix": np.asarray(c).tolist()} for name, c in zip(ids, own)],
        "cross_covariances": [{"images": list(pair), "matrix": matrix.tolist()} for pair, matrix in cross.items()],
    }
    report["file"] = FILE_NAME
    return document, report
