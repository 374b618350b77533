"""Ray bundles built from observations, their subsets and refusals, and Hourglassing from images."""

from __future__ import annotations

import numpy as np
import pytest

from gtsam_mig.estimation.hourglass import hourglass, hourglass_observations
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.geometry.rays import RayBundle
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.errors import DegenerateGeometryError, InputError


@pytest.fixture(scope="module")
def testbed():
    return datasets.reference_testbed()


def test_subset_is_the_chosen_rays(testbed):
    rays = testbed.ray_bundle()
    chosen = [907, 3, 450, 3]
    part = rays.subset(chosen)
    np.testing.assert_array_equal(part.upper, rays.upper[chosen])
    np.testing.assert_array_equal(part.lower, rays.lower[chosen])
    assert part.crs == rays.crs and len(part) == 4
    np.testing.assert_array_equal(rays.subset(np.array([2.0, 5.0])).upper, rays.upper[[2, 5]])
    for bad in ([-1], [1000], [0.5], [True]):  # numpy would wrap -1 and truncate 0.5
        with pytest.raises(InputError):
            rays.subset(bad)


def test_zero_length_rays_are_refused(testbed):
    rays = testbed.ray_bundle(range(6))
    lower = rays.lower.copy()
    lower[4] = rays.upper[4]
    with pytest.raises(DegenerateGeometryError, match="ray 4 has zero length"):
        RayBundle(rays.upper, lower, rays.crs)


def test_hourglass_from_observations(testbed):
    """hourglass_observations is the Hourglass of the observations' rays; sampling them at other
    heights finds the same waist to millimetres (the linearized models' rays are straight in UTM
    easting, northing and height, not quite in the ENU metres Hourglass sweeps: 8 mm at 200 m
    from the default planes); the waist lies within decimetres of the MIG point, as on the logged
    rays."""
    observations = testbed.observations(range(0, 1000, 25))
    glass = hourglass_observations(observations, rotate=False)
    rays = RayBundle.from_observations(observations)
    np.testing.assert_allclose(glass.point, hourglass(rays, rotate=False).point, atol=1e-9)
    elsewhere = hourglass_observations(observations, heights=(1900.0, 1500.0), rotate=False)
    assert 1e-4 < np.linalg.norm(elsewhere.point - glass.point) < 0.02
    mig = geoposition(observations).point
    assert np.linalg.norm(glass.point - mig) < 0.5
    logged = hourglass(testbed.ray_bundle(range(0, 1000, 25)), rotate=False).point
    assert np.linalg.norm(glass.point - logged) < 0.5
    assert glass.degenerate is False and len(glass.minima) >= 1
