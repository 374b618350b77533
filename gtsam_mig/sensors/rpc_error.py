"""The RPC00B error model as adjustable image-space parameters.

RPC00B carries two accuracy fields, both RMS metres per horizontal ground axis, -1 when unknown:
ERR_BIAS, the error common to every point of the image, and ERR_RAND, the point-to-point error.
An RPC image here becomes g(X, p) = rpc(X) + p_offset (+ an optional affine term
M(p) n(rpc(X)), n the RPC's normalised image coordinates): the bias is a per-image parameter
whose prior is ERR_BIAS carried into pixels by the RPC's own ground partials,
C_offset = B_h (ERR_BIAS^2 I) B_h', and ERR_RAND likewise becomes the measurement covariance.
Folded (factor a/c) and explicit (factor b) forms then work as for any sensor.

An unknown error (-1 or absent) is never taken as zero: building the model raises
:class:`~gtsam_mig.plumbing.errors.UnknownAccuracyError` unless an assumed value is given, in which case a
warning says so and :attr:`BiasedRPCModel.error_source` records it. Hourglassing needs no error
model at all (:func:`gtsam_mig.estimation.hourglass.hourglass_observations` works on bare RPCs).
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gtsam_mig.geodesy.frames import GEODETIC, LocalFrame
from gtsam_mig.plumbing.errors import InputError, UnknownAccuracyError
from gtsam_mig.plumbing.validation import covariance_matrix, finite_array, finite_number
from gtsam_mig.sensors.base import Projection, SensorModel
from gtsam_mig.sensors.rpc import RPCCoefficients, RPCModel


class AssumedAccuracyWarning(UserWarning):
    """An image's RPC accuracy is unknown and an assumed value is used instead."""


def ground_to_pixel_scale(rpc: RPCModel) -> NDArray[np.float64]:
    """B_h (2 x 2): pixels per metre East and North at the RPC's reference point."""
    c = rpc.coefficients
    point = np.array([c.lon_offset, c.lat_offset, c.height_offset])
    frame = LocalFrame.at(point, GEODETIC)
    b = rpc.project(point[None, :]).ground_partials[0] @ frame.jacobian_to_crs(np.zeros(3), GEODETIC)
    return b[:, :2]


def _accuracy(value: float | None, assumed: float | None, field: str, name: str) -> tuple[float, str]:
    if value is not None:
        return value, f"{field} {value:g} m (file)"
    if assumed is None:
        raise UnknownAccuracyError(
            f"{field} of {name or 'the image'} is unknown (-1 or absent); it is not taken as zero. Pass an assumed "
            "value, or locate by Hourglassing, which needs no error model"
        )
    warnings.warn(f"{field} of {name or 'the image'} is unknown; assuming {assumed:g} m", AssumedAccuracyWarning, stacklevel=4)
    return float(assumed), f"{field} {assumed:g} m (assumed; file: unknown)"


def random_covariance(rpc: RPCModel, assumed_rand_m: float | None = None) -> tuple[NDArray[np.float64], str]:
    """ERR_RAND carried into pixels, B_h (ERR_RAND^2 I) B_h' (2 x 2), and where the value came from.

    The measurement covariance of a point in an image whose bias is adjusted by another model
    (an ISD's pushbroom parameters); :class:`BiasedRPCModel` computes the same.

    Raises
    ------
    UnknownAccuracyError
        ERR_RAND unknown and no assumption given.
    """
    assumed = None if assumed_rand_m is None else finite_number(assumed_rand_m, "assumed_rand_m", minimum=0.0)
    rand, source = _accuracy(rpc.coefficients.err_rand, assumed, "ERR_RAND", rpc.name)
    scale = ground_to_pixel_scale(rpc)
    return rand**2 * scale @ scale.T, source


class BiasedRPCModel(SensorModel):
    """An RPC with image-space bias parameters whose prior comes from ERR_BIAS.

    Parameters
    ----------
    rpc : RPCModel
    affine : bool
        Add four affine parameters (pixels per normalised image coordinate).
    assumed_bias_m, assumed_rand_m : float, optional
        Used only where the file's ERR_BIAS / ERR_RAND are unknown.
    affine_sigma : float
        Prior sigma (pixels at the image edge) of the affine terms.
    parameters : (2,) or (6,), optional
        Nominal parameter values (default zero).
    """

    crs = GEODETIC

    def __init__(
        self,
        rpc: RPCModel,
        affine: bool = False,
        assumed_bias_m: float | None = None,
        assumed_rand_m: float | None = None,
        affine_sigma: float = 1.0,
        parameters: ArrayLike | None = None,
    ):
        if not isinstance(rpc, RPCModel):
            raise InputError(f"rpc must be an RPCModel, got {type(rpc).__name__}")
        self.rpc = rpc
        self.affine = bool(affine)
        c = rpc.coefficients
        assumed_bias_m = None if assumed_bias_m is None else finite_number(assumed_bias_m, "assumed_bias_m", minimum=0.0)
        assumed_rand_m = None if assumed_rand_m is None else finite_number(assumed_rand_m, "assumed_rand_m", minimum=0.0)
        affine_sigma = finite_number(affine_sigma, "affine_sigma", minimum=0.0)
        bias, bias_source = _accuracy(c.err_bias, assumed_bias_m, "ERR_BIAS", rpc.name)
        rand, rand_source = _accuracy(c.err_rand, assumed_rand_m, "ERR_RAND", rpc.name)
        self.error_source = f"{bias_source}; {rand_source}"
        scale = ground_to_pixel_scale(rpc)
        k = 6 if self.affine else 2
        covariance = np.zeros((k, k))
        covariance[:2, :2] = bias**2 * scale @ scale.T
        if self.affine:
            covariance[2:, 2:] = np.eye(4) * affine_sigma**2
        self._covariance = covariance
        #: ERR_RAND in pixels: the measurement covariance of a point in this image.
        self.random_covariance = rand**2 * scale @ scale.T
        self.parameters = np.zeros(k) if parameters is None else finite_array(parameters, (k,), "parameters")
        self._bias_partials = np.zeros((1, 2, k))
        self._bias_partials[0, 0, 0] = self._bias_partials[0, 1, 1] = 1.0

    @property
    def n_parameters(self) -> int:
        return len(self.parameters)

    @property
    def parameter_covariance(self) -> NDArray[np.float64]:
        return self._covariance

    def with_parameter_covariance(self, covariance: ArrayLike, source: str) -> BiasedRPCModel:
        """This model with C_p replaced by `covariance` (k x k, symmetric positive semi-definite),
        e.g. a bundle adjustment's full posterior, which the file's scalar ERR_BIAS cannot carry;
        `source` says where it comes from (in :attr:`error_source`). ERR_RAND is kept."""
        k = self.n_parameters
        replaced = covariance_matrix(covariance, k, "parameter covariance", allow_singular=True)
        model = copy.copy(self)
        model._covariance = replaced
        model.error_source = f"C_p from {source}; {self.error_source.split('; ', 1)[-1]}"
        return model

    @property
    def reference_height(self) -> float:
        return self.rpc.reference_height

    def _normalised(self, image: NDArray[np.float64]) -> NDArray[np.float64]:
        c = self.rpc.coefficients
        return np.column_stack([(image[:, 0] - c.samp_offset) / c.samp_scale, (image[:, 1] - c.line_offset) / c.line_scale])

    def project(self, ground: ArrayLike, parameters: ArrayLike | None = None) -> Projection:
        p = self.parameters + self.checked_parameters(parameters)
        base = self.rpc.project(ground)
        m = len(base.image)
        image = base.image + p[:2] if p[:2].any() else base.image
        b = base.ground_partials
        # d(image)/d(bias) = I in every row: copies of one block (~2x faster than zeros and two strided writes)
        a = np.repeat(self._bias_partials, m, axis=0)
        if self.affine:
            c = self.rpc.coefficients
            n = self._normalised(base.image)
            mixing = p[2:].reshape(2, 2)
            image = image + n @ mixing.T
            a[:, 0, 2:4] = n
            a[:, 1, 4:6] = n
            b = (np.eye(2) + mixing / np.array([c.samp_scale, c.line_scale])) @ b
        return Projection(image, b, a)

    def image_to_ground(self, image: ArrayLike, height: float, parameters: ArrayLike | None = None) -> NDArray[np.float64]:
        """Remove the bias (a fixed point for the affine term, a contraction), then the RPC's."""
        p = self.parameters + self.checked_parameters(parameters)
        x = finite_array(image, (2,), "image point") - p[:2]
        raw = x.copy()
        if self.affine:
            mixing = p[2:].reshape(2, 2)
            for _ in range(50):
                updated = x - self._normalised(raw[None, :])[0] @ mixing.T
                if np.max(np.abs(updated - raw)) < 1e-10:
                    break
                raw = updated
        return self.rpc.image_to_ground(raw, height)

    def image_to_ground_many(self, images: ArrayLike, height: float) -> NDArray[np.float64]:
        """:meth:`image_to_ground` of (m, 2) image points, vectorised (the same fixed point per point)."""
        return self.rpc.image_to_ground_many(self._unbiased(images), height)

    def image_to_ground_many_with_partials(
        self, images: ArrayLike, height: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """:meth:`image_to_ground_many` and :meth:`project`'s ground partials there, from the
        RPC's last Newton evaluation (the affine terms' factor applied as in :meth:`project`)."""
        ground, b = self.rpc.image_to_ground_many_with_partials(self._unbiased(images), height)
        if self.affine:
            c = self.rpc.coefficients
            b = (np.eye(2) + self.parameters[2:].reshape(2, 2) / np.array([c.samp_scale, c.line_scale])) @ b
        return ground, b

    def _unbiased(self, images: ArrayLike) -> NDArray[np.float64]:
        """(m, 2) image points with the bias removed: the RPC's image points (the fixed point of
        :meth:`image_to_ground` per point)."""
        p = self.parameters
        x = finite_array(images, (None, 2), "image points") - p[:2]
        raw = x.copy()
        if self.affine:
            mixing = p[2:].reshape(2, 2)
            active = np.arange(len(x))
            for _ in range(50):
                updated = x[active] - self._normalised(raw[active]) @ mixing.T
                moving = np.max(np.abs(updated - raw[active]), axis=1) >= 1e-10
                raw[active[moving]] = updated[moving]
                active = active[moving]
                if not len(active):
                    break
        return raw


@dataclass(frozen=True)
class FoldedRPC:
    """An RPC with an adjustment's parameters built into its coefficients.

    Attributes
    ----------
    coefficients : RPCCoefficients
    exact : bool
        True when the folded RPC equals the biased model everywhere (to rounding).
    max_error, rms_error : float
        Pixels between the folded RPC and the biased model (0 when exact; otherwise over the
        refitting grid).
    note : str
        How the parameters were folded.
    """

    coefficients: RPCCoefficients
    exact: bool
    max_error: float
    rms_error: float
    note: str


def fold_parameters(model: BiasedRPCModel, parameters: ArrayLike | None = None, height_range: tuple[float, float] | None = None) -> FoldedRPC:
    """The RPC00B coefficients that reproduce `model` with `parameters` (default its nominal ones).

    With x = N_S / D_S * SAMP_SCALE + SAMP_OFF (and likewise the line), the bias p = (dx, dy) is
    exactly SAMP_OFF + dx, LINE_OFF + dy. The affine term adds M n with n = (N_S / D_S, N_L / D_L):
    its diagonal is exactly SAMP_SCALE + M_00, LINE_SCALE + M_11, but an off-diagonal term adds
    the *line* ratio to the sample (two different denominators), which no single RPC00B ratio
    represents; then the biased model is refitted (:func:`~gtsam_mig.sensors.rpc_fit.fit_rpc`)
    over the RPC's ground box and `height_range` (default its height validity), and the fit's
    error is reported.
    """
    from dataclasses import replace

    p = model.parameters + model.checked_parameters(parameters)
    c = model.rpc.coefficients
    folded = replace(c, samp_offset=c.samp_offset + p[0], line_offset=c.line_offset + p[1])
    if not model.affine:
        return FoldedRPC(folded, True, 0.0, 0.0, "bias folded into SAMP_OFF / LINE_OFF (exact)")
    m = p[2:].reshape(2, 2)
    folded = replace(folded, samp_scale=c.samp_scale + m[0, 0], line_scale=c.line_scale + m[1, 1])
    if m[0, 1] == 0 and m[1, 0] == 0:
        return FoldedRPC(folded, True, 0.0, 0.0, "bias into SAMP_OFF / LINE_OFF, affine scale into SAMP_SCALE / LINE_SCALE (exact)")
    from gtsam_mig.sensors.rpc_fit import fit_rpc

    heights = (c.height_offset - c.height_scale, c.height_offset + c.height_scale) if height_range is None else height_range
    fit = fit_rpc(model, (c.lon_offset - c.lon_scale, c.lon_offset + c.lon_scale), (c.lat_offset - c.lat_scale, c.lat_offset + c.lat_scale),
                  heights, err_bias=c.err_bias, err_rand=c.err_rand, parameters=model.checked_parameters(parameters))
    return FoldedRPC(fit.coefficients, False, fit.max_error, fit.rms_error,
                     f"affine cross terms are not RPC00B ratios: refitted (max {fit.max_error:.3g} px, RMS {fit.rms_error:.3g} px)")
