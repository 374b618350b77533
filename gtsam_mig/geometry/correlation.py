"""Known correlations between images: one joint covariance of all images' sensor-parameter corrections.

Settergren & Merickel (2017, sec 2) say MIG "is capable of appropriately handling known
correlations" and then take every image independent: C_p = diag(C_p,i). Here C_p is the joint
covariance of the corrections p = (p_1, ..., p_n), block (i, j) = C_p,ij = Cov(p_i, p_j), and the
folded image-space covariance of eq (5, 7) becomes the full 2n x 2n

    Sigma = C_m + A C_p A',    A = diag(A_i),    block (i, j) = delta_ij C_m,i + A_i C_p,ij A_j',

whose inverse is the weight W of eq (4, 6) (:class:`JointLinearization`). Three ways to say what
C_p,ij is (:class:`JointParameterCovariance`):

(a) :meth:`~JointParameterCovariance.from_blocks`: explicit cross-covariance blocks C_p,ij;
(b) :meth:`~JointParameterCovariance.temporal`: the Community Sensor Model's four-parameter
    temporal correlation (CSM 3.0.3 ``csm::FourParameterCorrelationModel``,
    :class:`FourParameterCorrelation`) between images of one sensor: parameters m, m' of one
    correlation group correlate by rho(t_i - t_j), Cov(p_i,m, p_j,m') = rho sigma_i,m sigma_j,m'
    (CSM's ``getCrossCovarianceMatrix``); zero across groups and across sensors;
(c) :meth:`~JointParameterCovariance.same_pass`: images of one pass share a fraction rho of
    each parameter's error, p_i = S_i (sqrt(rho) z + sqrt(1 - rho) u_i) with z, u_i ~ N(0, I)
    and S_i = C_p,i^(1/2): C_p,ij = rho S_i S_j' (rho C_p when the images' C_p are equal).

Images linked by no cross block are independent, so the joint is held per *correlation group*
(the connected images) and zero across groups: n = 1000 images in 10 groups of 100 are ten
1800 x 1800 matrices, not one 18000 x 18000 (2.6 GB); a joint over :data:`MEMORY_LIMIT` is refused
before it is allocated.

The covariance floor (:mod:`gtsam_mig.estimation.correlation_floor`) needs, for each image, the
cross-covariance R_i between the image and a copy of itself (same sensor, time and pass): rho C_p,i
for (c), CSM's rho(0) = a for (b), a fraction the user gives for (a).
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import linalg, sparse
from scipy.sparse import csgraph

from gtsam_mig.geometry.observations import ObservationSet, RayLinearization
from gtsam_mig.plumbing.errors import CovarianceError, InputError, ShapeError
from gtsam_mig.plumbing.validation import covariance_matrix, finite_number
from gtsam_mig.sensors.dg_isd import DigitalGlobeImage

#: Largest joint parameter covariance held in memory (bytes, all groups together).
MEMORY_LIMIT = 2**30
#: A correlation matrix (the joint scaled to unit diagonal) with an eigenvalue below -PSD_TOLERANCE
#: is not positive semi-definite; above it the deficit is rounding.
PSD_TOLERANCE = 1e-9
#: Relative difference allowed between a joint's diagonal block and the sensor's own C_p.
DIAGONAL_RTOL = 1e-9


@dataclass(frozen=True)
class FourParameterCorrelation:
    """CSM 3.0.3 ``csm::FourParameterCorrelationModel``: the correlation of one parameter group in time.

    rho(dt) = a (alpha + (1 - alpha) (1 + beta) / (beta + exp(|dt| / tau))), so rho(0) = a and
    rho -> a alpha as |dt| grows.

    Attributes
    ----------
    a, alpha : float
        In [0, 1].
    beta : float
        >= 0.
    tau : float
        > 0, seconds.

    Raises
    ------
    InputError
        A parameter outside its domain (CSM's ``setCorrelationGroupParameters`` refuses them too).
    """

    a: float
    alpha: float
    beta: float
    tau: float

    def __post_init__(self) -> None:
        for name in ("a", "alpha"):
            value = finite_number(getattr(self, name), f"correlation parameter {name}", minimum=0.0)
            if value > 1.0:
                raise InputError(f"correlation parameter {name} must be in [0, 1], got {value!r}")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "beta", finite_number(self.beta, "correlation parameter beta", minimum=0.0))
        object.__setattr__(self, "tau", finite_number(self.tau, "correlation parameter tau", minimum=0.0, strict=True))

    def __call__(self, dt: ArrayLike) -> NDArray[np.float64]:
        """rho(dt) for time differences `dt` (seconds), any shape."""
        with np.errstate(over="ignore"):  # exp overflows to inf far apart: rho -> a alpha, exactly
            decay = (1.0 + self.beta) / (self.beta + np.exp(np.abs(np.asarray(dt, dtype=float)) / self.tau))
        return self.a * (self.alpha + (1.0 - self.alpha) * decay)


@dataclass(frozen=True)
class ParameterGroup:
    """A CSM correlation group: the parameter indices (of every image of a sensor) sharing one model."""

    parameters: tuple[int, ...]
    model: FourParameterCorrelation


@dataclass(frozen=True)
class ImageAcquisition:
    """What a correlation model needs to know of an image: its sensor, time and pass.

    Attributes
    ----------
    image_id : str
    sensor_id : str, optional
        The satellite (an ISD's IMD/IMAGE/SATID).
    time : numpy.datetime64, ISO 8601 string or seconds, optional
        UTC of acquisition.
    pass_id : str, optional
        The pass, when known; :func:`pass_labels` otherwise groups a sensor's images by time.
    """

    image_id: str
    sensor_id: str | None = None
    time: np.datetime64 | str | float | None = None
    pass_id: str | None = None

    @classmethod
    def from_digitalglobe(cls, image: DigitalGlobeImage, image_id: str = "") -> ImageAcquisition:
        """Sensor and middle-line time of an ISD file."""
        return cls(image_id or image.geometry.name, image.satellite, image.acquisition_time)


#: Images of one sensor taken less than this apart (s) count as one pass in :func:`pass_labels`.
PASS_GAP = 600.0


def pass_labels(acquisitions: Sequence[ImageAcquisition], max_gap: float = PASS_GAP) -> list[str]:
    """One pass label per image: its ``pass_id``, or its sensor and the start of the chain of
    that sensor's images each less than `max_gap` seconds after the last.

    Raises
    ------
    InputError
        An image without ``pass_id`` has no sensor id or no time (naming it).
    """
    max_gap = finite_number(max_gap, "max_gap", minimum=0.0)
    labels: list[str | None] = [a.pass_id for a in acquisitions]
    seconds = _seconds([a.time for a in acquisitions])
    timed: dict[str, list[tuple[float, int]]] = {}
    for i, a in enumerate(acquisitions):
        if a.pass_id is not None:
            continue
        if a.sensor_id is None or seconds[i] is None:
            missing = "sensor id" if a.sensor_id is None else "acquisition time"
            raise InputError(f"image {i} ({a.image_id or '?'}) has no {missing}, so its pass is unknown: give a pass id")
        timed.setdefault(a.sensor_id, []).append((float(seconds[i]), i))
    for sensor, images in timed.items():
        images.sort()
        start = 0
        for k, (t, i) in enumerate(images):
            if k and t - images[k - 1][0] >= max_gap:
                start = k
            labels[i] = f"{sensor} pass {start}"
    return [str(label) for label in labels]


def _seconds(times: Sequence[np.datetime64 | float | str | None]) -> list[float | None]:
    """Acquisition times as seconds (datetimes and ISO strings relative to the earliest)."""
    kinds = {type(t) for t in times if t is not None}
    if not kinds:
        return [None] * len(times)
    if kinds <= {float, int, np.float64}:
        return [None if t is None else finite_number(t, "acquisition time") for t in times]
    try:
        stamps = [None if t is None else np.datetime64(t.rstrip("Z") if isinstance(t, str) else t, "ns") for t in times]
    except (ValueError, TypeError) as exc:
        raise InputError(f"acquisition times must all be datetimes (or ISO strings) or all seconds: {exc}") from None
    epoch = min(s for s in stamps if s is not None)
    return [None if s is None else float((s - epoch) / np.timedelta64(1, "ns")) * 1e-9 for s in stamps]


def _square_root(covariance: NDArray[np.float64]) -> NDArray[np.float64]:
    """The symmetric PSD square root C^(1/2) (eigh; negative rounding clipped)."""
    eigenvalues, vectors = np.linalg.eigh(covariance)
    return (vectors * np.sqrt(np.clip(eigenvalues, 0.0, None))) @ vectors.T


@dataclass(frozen=True)
class CorrelationGroup:
    """Images whose parameters correlate, and their joint C_p.

    Attributes
    ----------
    images : (m,) int
        Indices of the images (ascending), m >= 2.
    matrix : (K, K)
        The joint C_p of these images, K = sum of their k_i, in image order.
    offsets : (m + 1,) int
        Image j's rows are offsets[j]:offsets[j + 1].
    """

    images: NDArray[np.intp]
    matrix: NDArray[np.float64]
    offsets: NDArray[np.intp]

    def block(self, a: int, b: int) -> NDArray[np.float64]:
        """C_p,ij of the group's a-th and b-th images."""
        o = self.offsets
        return self.matrix[o[a] : o[a + 1], o[b] : o[b + 1]]

    @cached_property
    def components(self) -> list[NDArray[np.intp]]:
        """:func:`independent_blocks` of :attr:`matrix`."""
        return independent_blocks(self.matrix)


def independent_blocks(matrix: NDArray[np.float64]) -> list[NDArray[np.intp]]:
    """The rows of `matrix` split into sets no non-zero entry links (connected components of its
    pattern): the matrix is block diagonal after permuting them, so it is PSD iff every block
    is, and a square root is one per block. CSM's one-parameter groups with a diagonal C_p
    split an m-image group into k blocks of m: (m k)^3 work becomes k m^3."""
    count, labels = csgraph.connected_components(sparse.csr_matrix(matrix != 0), directed=False)
    order = np.argsort(labels, kind="stable")
    return np.split(order, np.cumsum(np.bincount(labels, minlength=count))[:-1])


def _offsets(sizes: Sequence[int]) -> NDArray[np.intp]:
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)


@dataclass(frozen=True)
class JointParameterCovariance:
    """The joint covariance C_p of n images' parameter corrections (module docstring).

    Build it with :meth:`independent`, :meth:`from_blocks`, :meth:`temporal` or :meth:`same_pass`.

    Attributes
    ----------
    image_ids : tuple of str
    covariances : tuple of (k_i, k_i)
        The diagonal blocks C_p,i (each image's sensor's own C_p).
    groups : tuple of CorrelationGroup
        The correlated images; an image in none is independent of all others.
    replicas : tuple of (k_i, k_i), or None
        R_i, the cross-covariance of image i with a copy of itself (module docstring); None when
        the model does not say (explicit blocks without a shared fraction).
    model : str
        How C_p was built, for reports.
    """

    image_ids: tuple[str, ...]
    covariances: tuple[NDArray[np.float64], ...]
    groups: tuple[CorrelationGroup, ...]
    replicas: tuple[NDArray[np.float64], ...] | None
    model: str

    def __len__(self) -> int:
        return len(self.covariances)

    @cached_property
    def group_index(self) -> NDArray[np.intp]:
        """(n,) the group of each image, -1 for an independent image."""
        index = np.full(len(self), -1, dtype=np.intp)
        for g, group in enumerate(self.groups):
            index[group.images] = g
        return index

    @property
    def nbytes(self) -> int:
        return sum(g.matrix.nbytes for g in self.groups)

    def block(self, i: int, j: int) -> NDArray[np.float64]:
        """C_p,ij (k_i x k_j)."""
        if i == j:
            return self.covariances[i]
        g = self.group_index
        if g[i] < 0 or g[i] != g[j]:
            return np.zeros((len(self.covariances[i]), len(self.covariances[j])))
        group = self.groups[g[i]]
        a, b = np.searchsorted(group.images, [i, j])
        return group.block(int(a), int(b))

    def dense(self, memory_limit: int = MEMORY_LIMIT) -> NDArray[np.float64]:
        """The whole (sum k_i)^2 matrix (small problems and tests)."""
        offsets = _offsets([len(c) for c in self.covariances])
        _check_memory(int(offsets[-1]), memory_limit, "the dense joint parameter covariance")
        out = linalg.block_diag(*self.covariances)
        for group in self.groups:
            rows = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in group.images])
            out[np.ix_(rows, rows)] = group.matrix
        return out

    def subset(self, indices: ArrayLike) -> JointParameterCovariance:
        """The joint of the images at `indices` (in that order), as :meth:`ObservationSet.subset`."""
        chosen = np.asarray(indices, dtype=np.intp)
        position = np.full(len(self), -1, dtype=np.intp)
        position[chosen] = np.arange(len(chosen))
        groups = []
        for group in self.groups:
            keep = np.flatnonzero(position[group.images] >= 0)
            if len(keep) < 2:
                continue
            order = keep[np.argsort(position[group.images[keep]], kind="stable")]  # the new image order
            rows = np.concatenate([np.arange(group.offsets[a], group.offsets[a + 1]) for a in order])
            sizes = [len(self.covariances[group.images[a]]) for a in order]
            groups.append(CorrelationGroup(position[group.images[order]], group.matrix[np.ix_(rows, rows)], _offsets(sizes)))
        return JointParameterCovariance(
            tuple(self.image_ids[i] for i in chosen),
            tuple(self.covariances[i] for i in chosen),
            tuple(groups),
            None if self.replicas is None else tuple(self.replicas[i] for i in chosen),
            self.model,
        )

    # ----------------------------------------------------------------- constructors

    @classmethod
    def independent(cls, covariances: Sequence[ArrayLike], image_ids: Sequence[str] | None = None) -> JointParameterCovariance:
        """C_p = diag(C_p,i): the paper's assumption (every floor zero)."""
        blocks, ids = _diagonal(covariances, image_ids)
        return cls(ids, blocks, (), tuple(np.zeros_like(c) for c in blocks), "independent")

    @classmethod
    def from_blocks(
        cls,
        covariances: Sequence[ArrayLike],
        cross: Mapping[tuple[int | str, int | str], ArrayLike],
        image_ids: Sequence[str] | None = None,
        *,
        shared_fraction: float | None = None,
        memory_limit: int = MEMORY_LIMIT,
    ) -> JointParameterCovariance:
        """(a) Explicit cross-covariance blocks: ``cross[(i, j)]`` = C_p,ij (k_i x k_j), i != j.

        Keys are image indices or ids; (j, i) is the transpose and need not be given (if it is,
        it must agree). `shared_fraction` c in [0, 1] says a copy of image i would correlate
        with it by c C_p,i (for the covariance floor); without it no floor is reported.

        Raises
        ------
        InputError, ShapeError
            An unknown image, a block of the wrong shape, a block given twice differently.
        CovarianceError
            The joint is not positive semi-definite (naming the images).
        """
        blocks, ids = _diagonal(covariances, image_ids)
        where = {name: i for i, name in enumerate(ids) if name}
        n = len(blocks)

        def index(key: int | str) -> int:
            if isinstance(key, str):
                if key not in where:
                    raise InputError(f"cross-covariance block names an unknown image {key!r}")
                return where[key]
            if isinstance(key, bool) or not isinstance(key, (int, np.integer)) or not 0 <= key < n:
                raise InputError(f"cross-covariance block names image {key!r}, not an index in 0..{n - 1}")
            return int(key)

        pairs: dict[tuple[int, int], NDArray[np.float64]] = {}
        for (ki, kj), value in cross.items():
            i, j = index(ki), index(kj)
            if i == j:
                raise InputError(f"cross-covariance block ({ki!r}, {kj!r}) is a diagonal block: that is the sensor's own C_p")
            block = np.asarray(value, dtype=float)
            if block.shape != (len(blocks[i]), len(blocks[j])):
                raise ShapeError(f"C_p,ij of images {ids[i] or i} and {ids[j] or j} has shape {block.shape}, "
                                 f"expected {(len(blocks[i]), len(blocks[j]))}")
            if not np.all(np.isfinite(block)):
                raise InputError(f"C_p,ij of images {ids[i] or i} and {ids[j] or j} holds NaN or infinite values")
            if i > j:
                i, j, block = j, i, block.T
            if (i, j) in pairs and not np.allclose(pairs[(i, j)], block, rtol=1e-12, atol=0.0):
                raise InputError(f"cross-covariance of images {ids[i] or i} and {ids[j] or j} is given twice, differently")
            pairs[(i, j)] = block
        links = [(i, j) for (i, j), b in pairs.items() if np.any(b)]
        members = _components(n, links)
        groups = []
        for images in members:
            offsets = _offsets([len(blocks[i]) for i in images])
            _check_memory(int(offsets[-1]), memory_limit, "a correlation group's joint parameter covariance")
            matrix = linalg.block_diag(*(blocks[i] for i in images))
            local = {i: a for a, i in enumerate(images)}
            for (i, j), b in pairs.items():
                if i in local and j in local:
                    a, c = local[i], local[j]
                    matrix[offsets[a] : offsets[a + 1], offsets[c] : offsets[c + 1]] = b
                    matrix[offsets[c] : offsets[c + 1], offsets[a] : offsets[a + 1]] = b.T
            _check_psd(matrix, offsets, images, ids)
            groups.append(CorrelationGroup(np.array(images, dtype=np.intp), matrix, offsets))
        _check_memory_total(groups, memory_limit)
        replicas = None
        if shared_fraction is not None:
            c = _fraction(shared_fraction, "shared_fraction")
            replicas = tuple(c * b for b in blocks)
        return cls(ids, blocks, tuple(groups), replicas, "explicit cross-covariance blocks")

    @classmethod
    def same_pass(
        cls,
        covariances: Sequence[ArrayLike],
        passes: Sequence[Hashable | None],
        rho: float,
        image_ids: Sequence[str] | None = None,
        *,
        memory_limit: int = MEMORY_LIMIT,
    ) -> JointParameterCovariance:
        """(c) Images of one pass share a fraction `rho` of each parameter's error: C_p,ij = rho S_i S_j'.

        `passes` labels each image's pass (None: an image of its own). The joint is
        rho S S' + (1 - rho) diag(C_p,i) with S the stacked S_i: positive semi-definite for every
        rho in [0, 1], so it needs no check.

        Raises
        ------
        InputError
            `rho` outside [0, 1], `passes` of the wrong length, images of one pass with different k.
        """
        rho = _fraction(rho, "rho")
        blocks, ids = _diagonal(covariances, image_ids)
        labels = _labels(passes, len(blocks), "passes")
        roots = [_square_root(b) for b in blocks]
        groups = []
        for images in _grouped(labels):
            _same_size(blocks, images, ids, "pass")
            k = len(blocks[images[0]])
            _check_memory(k * len(images), memory_limit, "a pass's joint parameter covariance")
            stacked = np.vstack([roots[i] for i in images])
            matrix = rho * (stacked @ stacked.T)
            for a, i in enumerate(images):
                matrix[a * k : (a + 1) * k, a * k : (a + 1) * k] = blocks[i]
            groups.append(CorrelationGroup(np.array(images, dtype=np.intp), matrix, _offsets([k] * len(images))))
        _check_memory_total(groups, memory_limit)
        return cls(ids, blocks, tuple(groups), tuple(rho * b for b in blocks), f"same pass, rho = {rho:g}")

    @classmethod
    def temporal(
        cls,
        covariances: Sequence[ArrayLike],
        sensors: Sequence[str | None],
        times: Sequence[np.datetime64 | float | str | None],
        parameter_groups: Sequence[ParameterGroup],
        image_ids: Sequence[str] | None = None,
        *,
        memory_limit: int = MEMORY_LIMIT,
    ) -> JointParameterCovariance:
        """(b) CSM's temporal correlation between images of one sensor (module docstring).

        Parameters
        ----------
        covariances : sequence of (k_i, k_i)
            Each image's C_p,i.
        sensors : sequence of str or None
            Sensor id per image (None: the image correlates with none).
        times : sequence of datetime64, ISO string, seconds or None
            Acquisition times; all datetimes or all seconds.
        parameter_groups : sequence of ParameterGroup
            Disjoint parameter index sets, each with its model; a parameter in none is
            uncorrelated between images.

        Raises
        ------
        InputError
            An image of a sensor with other images has no time (naming it), groups overlap or
            name parameters the images do not have.
        CovarianceError
            The joint is not positive semi-definite (naming the images), e.g. a group of several
            parameters whose within-image correlation is weaker than rho across images.
        """
        blocks, ids = _diagonal(covariances, image_ids)
        n = len(blocks)
        labels = _labels(sensors, n, "sensors")
        if len(times) != n:
            raise ShapeError(f"{len(times)} acquisition times for {n} images")
        seconds = _seconds(times)
        used: set[int] = set()
        for group in parameter_groups:
            if not isinstance(group, ParameterGroup):
                raise InputError(f"parameter groups must be ParameterGroup, got {type(group).__name__}")
            overlap = used.intersection(group.parameters)
            if overlap:
                raise InputError(f"parameters {sorted(overlap)} are in more than one correlation group")
            used.update(group.parameters)
        groups = []
        sigma = [np.sqrt(np.clip(np.diag(b), 0.0, None)) for b in blocks]
        for images in _grouped(labels):
            missing = [i for i in images if seconds[i] is None]
            if missing:
                i = missing[0]
                raise InputError(
                    f"image {i} ({ids[i] or '?'}) of sensor {labels[i]!r} has no acquisition time: the temporal "
                    "correlation model needs the time of every image of a sensor"
                )
            k = _same_size(blocks, images, ids, "sensor")
            if used and max(used) >= k:
                raise InputError(f"correlation groups name parameter {max(used)}; the images of {labels[images[0]]!r} have {k}")
            m = len(images)
            _check_memory(k * m, memory_limit, "a sensor's joint parameter covariance")
            t = np.array([seconds[i] for i in images])
            s = np.array([sigma[i] for i in images])  # (m, k)
            cross = np.zeros((m, k, m, k))
            for group in parameter_groups:
                p = np.array(group.parameters, dtype=np.intp)
                rho = group.model(t[:, None] - t[None, :])
                cross[:, p[:, None], :, p[None, :]] = (
                    rho[None, None] * s[:, p].T[:, None, :, None] * s[:, p].T[None, :, None, :]
                )
            matrix = cross.reshape(m * k, m * k)
            for a, i in enumerate(images):
                matrix[a * k : (a + 1) * k, a * k : (a + 1) * k] = blocks[i]
            offsets = _offsets([k] * m)
            _check_psd(matrix, offsets, images, ids)
            groups.append(CorrelationGroup(np.array(images, dtype=np.intp), matrix, offsets))
        _check_memory_total(groups, memory_limit)
        replicas = [np.zeros_like(b) for b in blocks]
        for sizes in {len(b) for b in blocks}:
            same = [i for i, b in enumerate(blocks) if len(b) == sizes]
            s = np.array([sigma[i] for i in same])
            stacked = np.zeros((len(same), sizes, sizes))
            for group in parameter_groups:
                p = np.array(group.parameters, dtype=np.intp)
                if len(p) and p.max() < sizes:
                    stacked[:, p[:, None], p[None, :]] = group.model.a * s[:, p, None] * s[:, None, p]
            for i, replica in zip(same, stacked):
                replicas[i] = replica
        return cls(ids, blocks, tuple(groups), tuple(replicas), "CSM four-parameter temporal correlation")

    # ----------------------------------------------------------------- use with observations

    def check_observations(self, observations: ObservationSet) -> None:
        """Refuse a joint that does not belong to `observations`: another count, other image ids,
        or a diagonal block that is not the sensor's own C_p (CovarianceError naming the image)."""
        if len(observations) != len(self):
            raise ShapeError(f"the joint parameter covariance has {len(self)} images, the observations {len(observations)}")
        for i, (obs, name) in enumerate(zip(observations.observations, self.image_ids)):
            if name and obs.image_id and name != obs.image_id:
                raise InputError(f"image {i} is {obs.image_id!r} in the observations but {name!r} in the joint covariance")
        own = [obs.sensor.parameter_covariance for obs in observations.observations]
        same = [a.shape == b.shape for a, b in zip(own, self.covariances)]
        if all(same) and len({a.shape for a in own}) == 1:  # one vectorised comparison
            theirs, ours = np.array(own), np.array(self.covariances)
            scale = np.abs(theirs).max(axis=(1, 2), keepdims=True)
            same = list(np.all(np.abs(theirs - ours) <= DIAGONAL_RTOL * (np.abs(theirs) + scale), axis=(1, 2)))
        else:
            same = [s and np.allclose(b, a, rtol=DIAGONAL_RTOL, atol=DIAGONAL_RTOL * np.abs(a).max())
                    for s, a, b in zip(same, own, self.covariances)]
        if not all(same):
            i = same.index(False)
            raise CovarianceError(
                f"image {i} ({observations.image_ids[i] or '?'}): the joint covariance's diagonal block is not the "
                "sensor's own C_p"
            )

    def linearize(self, linearization: RayLinearization) -> JointLinearization:
        """Fold the joint C_p into image space at a linearisation (the module docstring's Sigma).

        Raises
        ------
        InputError
            The sensors do not provide their parameter partials A_i.
        CovarianceError
            A group's Sigma is not positive definite (naming its images).
        """
        if linearization.sensor_partials is None and self.groups:
            raise InputError("the sensors of these observations do not provide their parameter partials A_i")
        n = len(linearization.residual)
        if n != len(self):
            raise ShapeError(f"the joint parameter covariance has {len(self)} images, the linearisation {n}")
        covariances, lowers = [], []
        for g, group in enumerate(self.groups):
            sigma = self._folded(g, linearization)
            try:
                lower = linalg.cholesky(sigma, lower=True, check_finite=False)
            except linalg.LinAlgError:
                names = ", ".join(self.image_ids[i] or str(i) for i in group.images[:6])
                raise CovarianceError(
                    f"the joint image covariance C_m + A C_p A' of images {names}{', ...' if len(group.images) > 6 else ''} "
                    "is not positive definite"
                ) from None
            covariances.append(sigma)
            lowers.append(lower)
        return JointLinearization(linearization, self, tuple(covariances), tuple(lowers))

    @cached_property
    def _fold_cache(self) -> dict[int, tuple[bytes, NDArray[np.float64]]]:
        return {}

    def _folded(self, g: int, linearization: RayLinearization) -> NDArray[np.float64]:
        """Group g's Sigma at `linearization`, reused while its A_i and W_i^-1 are unchanged (a
        linearized model's are constant: the solver folds ten times at the same values)."""
        group = self.groups[g]
        key = b"".join(linearization.sensor_partials[i].tobytes() for i in group.images)
        key += linearization.image_covariance[group.images].tobytes()
        cached = self._fold_cache.get(g)
        if cached is None or cached[0] != key:
            cached = (key, _image_covariance(group, linearization))
            self._fold_cache[g] = cached
        return cached[1]

    def replica_image_covariance(
        self, linearization: RayLinearization
    ) -> tuple[NDArray[np.float64], tuple[NDArray[np.float64], ...]]:
        """The image-space covariance of what replicating every image cannot average away: per
        image A_i R_i A_i' (n, 2, 2), and per group its (2m x 2m) A C_p A' with those diagonal
        blocks (no C_m: measurement noise averages away).

        Raises
        ------
        InputError
            The joint has no replicas (:meth:`from_blocks` without a shared fraction), or the
            sensors do not provide A_i.
        """
        if self.replicas is None:
            raise InputError("this joint parameter covariance does not say how a copy of an image would correlate")
        if linearization.sensor_partials is None:
            raise InputError("the sensors of these observations do not provide their parameter partials A_i")
        replica = np.array([a @ r @ a.T for a, r in zip(linearization.sensor_partials, self.replicas)])
        groups = []
        for group in self.groups:
            sigma = _image_covariance(group, linearization, with_measurement=False)
            for idx, i in enumerate(group.images):
                sigma[2 * idx : 2 * idx + 2, 2 * idx : 2 * idx + 2] = replica[i]
            groups.append(sigma)
        return replica, tuple(groups)


def _image_covariance(
    group: CorrelationGroup, linearization: RayLinearization, with_measurement: bool = True
) -> NDArray[np.float64]:
    """Sigma_g = blockdiag(W_i^-1) + [A_i C_p,ij A_j']_(i != j), (2m x 2m), exploiting A's block diagonal."""
    a = [linearization.sensor_partials[i] for i in group.images]
    m = len(a)
    sizes = {x.shape[1] for x in a}
    if len(sizes) == 1:
        k = sizes.pop()
        stacked = np.array(a)  # (m, 2, k)
        # T[i] = A_i C_p,i. (2 x K), then Sigma[(i, a), (j, b)] = sum_l T[i, a, j, l] A_j[b, l]
        rows = stacked @ group.matrix.reshape(m, k, m * k)  # (m, 2, m k)
        rows = rows.reshape(m, 2, m, k).transpose(2, 3, 0, 1).reshape(m, k, 2 * m)
        sigma = (stacked @ rows).reshape(2 * m, 2 * m).T
    else:
        offsets = group.offsets
        sigma = np.empty((2 * m, 2 * m))
        for i in range(m):
            row = a[i] @ group.matrix[offsets[i] : offsets[i + 1]]
            for j in range(m):
                sigma[2 * i : 2 * i + 2, 2 * j : 2 * j + 2] = row[:, offsets[j] : offsets[j + 1]] @ a[j].T
    sigma = 0.5 * (sigma + sigma.T)
    if with_measurement:
        # the diagonal blocks are the per-image W_i^-1 the observations already hold
        for idx, i in enumerate(group.images):
            sigma[2 * idx : 2 * idx + 2, 2 * idx : 2 * idx + 2] = linearization.image_covariance[i]
    return sigma


@dataclass(frozen=True)
class JointLinearization:
    """A :class:`RayLinearization` whitened by the joint Sigma = L L' instead of per image.

    Rows of the whitened system: each group's L_g^-1 (its images' rows), then the independent
    images' own L_i^-1 rows, in image order.

    Attributes
    ----------
    base : RayLinearization
    joint : JointParameterCovariance
    covariances : tuple of (2m, 2m)
        Sigma_g of each group.
    lowers : tuple of (2m, 2m)
        Their lower Cholesky factors.
    """

    base: RayLinearization
    joint: JointParameterCovariance
    covariances: tuple[NDArray[np.float64], ...]
    lowers: tuple[NDArray[np.float64], ...]

    @cached_property
    def independent(self) -> NDArray[np.intp]:
        return np.flatnonzero(self.joint.group_index < 0)

    def _whiten(self, per_image: NDArray[np.float64], base_white: NDArray[np.float64]) -> NDArray[np.float64]:
        parts = []
        for group, lower in zip(self.joint.groups, self.lowers):
            rows = per_image[group.images].reshape(2 * len(group.images), per_image.shape[-1])
            parts.append(linalg.solve_triangular(lower, rows, lower=True, check_finite=False))
        parts.append(base_white[self.independent].reshape(2 * len(self.independent), per_image.shape[-1]))
        return np.vstack(parts)

    @cached_property
    def whitened_residual(self) -> NDArray[np.float64]:
        """L^-1 (g(X) - x), (2n,)."""
        return self._whiten(self.base.residual[:, :, None], self.base.whitened_residual[:, :, None]).ravel()

    @cached_property
    def whitened_partials(self) -> NDArray[np.float64]:
        """L^-1 B, (2n, 3)."""
        return self._whiten(self.base.ground_partials, self.base.whitened_partials)

    @cached_property
    def normal(self) -> NDArray[np.float64]:
        """B' Sigma^-1 B (3 x 3)."""
        wb = self.whitened_partials
        return wb.T @ wb

    def chi_square(self) -> float:
        """r' Sigma^-1 r."""
        return float(self.whitened_residual @ self.whitened_residual)

    @cached_property
    def weighted_partials(self) -> NDArray[np.float64]:
        """Sigma^-1 B in image order, (n, 2, 3): the GLS gain is C^g (Sigma^-1 B)'."""
        out = np.einsum("nji,njk->nik", self.base.whitener, self.base.whitened_partials)  # W_i B_i
        for group, lower in zip(self.joint.groups, self.lowers):
            b = self.base.ground_partials[group.images].reshape(-1, 3)
            out[group.images] = linalg.cho_solve((lower, True), b, check_finite=False).reshape(-1, 2, 3)
        return out

    def cross_covariance(self, group: int, rows: NDArray[np.intp], cols: NDArray[np.intp]) -> NDArray[np.float64]:
        """Sigma between the images `rows` and `cols` (positions inside group `group`), (2|rows|, 2|cols|)."""
        sigma = self.covariances[group].reshape(len(self.joint.groups[group].images), 2, -1, 2)
        return sigma[np.ix_(rows, [0, 1], cols, [0, 1])].reshape(2 * len(rows), 2 * len(cols))


def _diagonal(covariances: Sequence[ArrayLike], image_ids: Sequence[str] | None) -> tuple[tuple[NDArray[np.float64], ...], tuple[str, ...]]:
    blocks = []
    for i, c in enumerate(covariances):
        array = np.asarray(c, dtype=float)
        if array.ndim != 2 or array.shape[0] != array.shape[1]:
            raise ShapeError(f"C_p of image {i} has shape {array.shape}, expected a square matrix")
        blocks.append(covariance_matrix(array, array.shape[0], f"C_p of image {i}", allow_singular=True))
    if not blocks:
        raise ShapeError("a joint parameter covariance needs at least one image")
    ids = tuple("" for _ in blocks) if image_ids is None else tuple(str(s) for s in image_ids)
    if len(ids) != len(blocks):
        raise ShapeError(f"{len(ids)} image ids for {len(blocks)} covariances")
    return tuple(blocks), ids


def _fraction(value: float, name: str) -> float:
    x = finite_number(value, name, minimum=0.0)
    if x > 1.0:
        raise InputError(f"{name} must be in [0, 1], got {value!r}")
    return x


def _labels(labels: Sequence[Hashable | None], n: int, what: str) -> list[Hashable | None]:
    out = list(labels)
    if len(out) != n:
        raise ShapeError(f"{len(out)} {what} for {n} images")
    return out


def _grouped(labels: Sequence[Hashable | None]) -> list[list[int]]:
    """Images sharing a non-None label, in first-seen order, groups of two or more."""
    members: dict[Hashable, list[int]] = {}
    for i, label in enumerate(labels):
        if label is not None:
            members.setdefault(label, []).append(i)
    return [m for m in members.values() if len(m) > 1]


def _components(n: int, links: Sequence[tuple[int, int]]) -> list[list[int]]:
    """Connected images (union-find), groups of two or more, each ascending."""
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in links:
        parent[root(i)] = root(j)
    members: dict[int, list[int]] = {}
    for i in range(n):
        members.setdefault(root(i), []).append(i)
    return sorted((m for m in members.values() if len(m) > 1), key=lambda m: m[0])


def _same_size(blocks: Sequence[NDArray[np.float64]], images: Sequence[int], ids: Sequence[str], what: str) -> int:
    sizes = {len(blocks[i]) for i in images}
    if len(sizes) > 1:
        raise InputError(f"the images of one {what} ({', '.join(ids[i] or str(i) for i in images[:4])}, ...) have "
                         f"different numbers of parameters {sorted(sizes)}")
    return sizes.pop()


def _check_memory(size: int, limit: int, what: str) -> None:
    """Refuse a size x size float64 matrix over `limit` bytes before allocating it."""
    needed = 8 * size * size
    if needed > limit:
        raise InputError(
            f"{what} would be {size} x {size} doubles = {needed / 2**30:.3g} GiB, over the memory limit of "
            f"{limit / 2**30:.3g} GiB: split the images into smaller correlation groups, or raise memory_limit"
        )


def _check_memory_total(groups: Sequence[CorrelationGroup], limit: int) -> None:
    total = sum(g.matrix.nbytes for g in groups)
    if total > limit:
        raise InputError(
            f"the joint parameter covariance's {len(groups)} groups would take {total / 2**30:.3g} GiB together, over "
            f"the memory limit of {limit / 2**30:.3g} GiB: raise memory_limit or correlate fewer images"
        )


def _check_psd(matrix: NDArray[np.float64], offsets: NDArray[np.intp], images: Sequence[int], ids: Sequence[str]) -> None:
    """CovarianceError naming the images that carry a negative direction of `matrix`.

    Decided per :func:`independent_blocks` on the correlation matrix (unit diagonal; the
    parameters mix units): a Cholesky factorisation with a PSD_TOLERANCE shift succeeds exactly
    when no eigenvalue is below -PSD_TOLERANCE (to rounding); only a failure pays for the
    eigendecomposition that names the images.
    """
    sigma = np.sqrt(np.clip(np.diag(matrix), 0.0, None))
    owner = np.searchsorted(offsets, np.arange(len(matrix)), side="right") - 1
    unused = np.flatnonzero(sigma == 0)
    if len(unused) and np.any(matrix[unused]):
        i = images[owner[unused[np.argmax(np.abs(matrix[unused]).max(axis=1))]]]
        raise CovarianceError(f"the joint parameter covariance correlates a zero-variance parameter of image "
                              f"{ids[i] or i} with others: it is not positive semi-definite")
    for rows in independent_blocks(matrix):
        used = rows[sigma[rows] > 0]
        if len(used) < 2:
            continue
        correlation = matrix[np.ix_(used, used)] / np.outer(sigma[used], sigma[used])
        try:
            linalg.cholesky(correlation + PSD_TOLERANCE * np.eye(len(used)), lower=True, check_finite=False)
            continue
        except linalg.LinAlgError:
            pass
        eigenvalues, vectors = np.linalg.eigh(correlation)
        weight = np.bincount(owner[used], weights=vectors[:, 0] ** 2, minlength=len(images))
        order = np.argsort(-weight)
        culprits = order[: max(1, int(np.searchsorted(np.cumsum(weight[order]), 0.9)) + 1)][:6]
        names = ", ".join(ids[images[a]] or str(images[a]) for a in culprits)
        raise CovarianceError(
            f"the joint parameter covariance is not positive semi-definite: its correlation matrix has eigenvalue "
            f"{eigenvalues[0]:.3g}, carried by images {names}"
        )
