"""The tolerances of the Hourglass sweep (Settergren & Merickel 2017, sec 3), shared by the
scalar and numpy sweeps (:mod:`gtsam_mig.estimation.hourglass`) and the compiled one
(:mod:`gtsam_mig.estimation.hourglass_compiled`), so that all three call the same bundles
degenerate and merge the same roots."""

#: Rays whose cuts at both planes lie within this spread (m) count as coincident.
COINCIDENT_SPREAD_M = 1e-6
#: Rays whose direction differences spread less than this (radians) count as parallel.
PARALLEL_SPREAD_RAD = 1e-9
#: Rays count as coplanar when the spread d(lambda) stays below this fraction of its typical
#: size (the squared trace of the cut spread) everywhere: for exactly coplanar rays d is
#: rounding, which reaches ~1e-14 of that size (1e-14 settled some coplanar bundles), and a
#: bundle below 1e-12 has cuts a millionth as wide as they are long, no waist worth the name.
COPLANAR_SPREAD = 1e-12
#: Imaginary part (relative to 1 + |root|) below which a root of d'(lambda) counts as real; the
#: roots of a near-triple root split by ~eps^(1/3) = 6e-6 into the complex plane.
REAL_ROOT_TOL = 1e-4
#: The second pass cuts the bundle at z_min +/- this fraction of the first separation: d as a
#: function of height does not depend on the planes, but its quartic in lambda is computed from
#: cuts far from the waist and loses digits for a narrow fan (a 14-ray fan of 1.2 mrad: one
#: pass is 3e-5 m off with the waist between the planes, 1.2 mm with it 850 m below; two
#: passes 3e-8 m; tests/test_hourglass.py).
REFINE_FRACTION = 1e-3
