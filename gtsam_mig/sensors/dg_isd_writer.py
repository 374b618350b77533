"""Writing DigitalGlobe ISD XML: an adjusted pushbroom model back into its own file format.

An adjustment's corrections p (the 18 parameters of :mod:`gtsam_mig.sensors.pushbroom`, in the
orbital frame, polynomials in t - t_ref) are applied to the file's samples, exactly as
:meth:`~gtsam_mig.sensors.pushbroom.PushbroomGeometry.state` applies them at any time:

* EPH sample k at t_k: X_k + F_k' (dp + dv tau + da tau^2 / 2), V_k + F_k' (dv + da tau), F_k the
  orbital frame (rows along, cross, radial) at the sample, tau = t_k - t_ref;
* ATT sample j at t_j: q_j' = R(F_j' (dtheta + omega tau + alpha tau^2 / 2)) q_j.

Between samples the re-read model interpolates the corrected samples (cubic Hermite, slerp)
where the adjusted model corrects the interpolated state: the two differ by the correction's
curvature over one sample interval, far below a micro-pixel for the biases and rates of an
adjustment (checked on re-reading by :func:`gtsam_mig.io.bundle_outputs.write_outputs`).

The covariance columns carry the posterior where the adjustment estimated a block: the position
block C_pos (orbital) as F_k' C_pos F_k in every EPH row, the attitude block C_att as the
quaternion covariance (1/4) Xi(q) C_body Xi(q)' (C_body = T' C_att T, T = F R_body; the inverse
of :meth:`~gtsam_mig.sensors.pushbroom.Attitude.angle_covariance_at`). The posterior is one
matrix at t_ref written into every sample, and the file has no place for the cross-covariance
of position and attitude, which re-reading therefore loses. Blocks not estimated keep the
file's covariances. The RPB section becomes the adjusted model's refitted RPC.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gtsam_mig.plumbing.errors import FileFormatError, InputError
from gtsam_mig.plumbing.validation import finite_array
from gtsam_mig.sensors.pushbroom import N_PARAMETERS, Attitude, Ephemeris, PushbroomGeometry
from gtsam_mig.sensors.rpc import RPCCoefficients

_UPPER3 = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
_UPPER4 = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3)]


def _xi(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Xi(q) (n, 4, 3) of (n, 4) quaternions (x, y, z, s): d q = Xi(q) dtheta / 2."""
    x, y, z, s = q.T
    return np.stack(
        [np.stack([s, -z, y], -1), np.stack([z, s, -x], -1), np.stack([-y, x, s], -1), np.stack([-x, -y, -z], -1)], 1
    )


def adjusted_samples(
    geometry: PushbroomGeometry,
    parameters: NDArray[np.float64],
    covariance: NDArray[np.float64] | None = None,
    estimated: NDArray[np.bool_] | None = None,
) -> tuple[Ephemeris, Attitude]:
    """The ephemeris and attitude samples with corrections `parameters` (18,) applied (module docstring).

    Parameters
    ----------
    covariance : (18, 18), optional
        Posterior covariance of the corrections; with `estimated` (18,) bool, it replaces the
        file's position covariance when all of position was estimated, the attitude's when all of
        attitude was.
    """
    p = finite_array(parameters, (N_PARAMETERS,), "pushbroom parameters")
    eph, att = geometry.ephemeris, geometry.attitude
    tau = (eph.times - geometry.reference_time)[:, None]
    frame = geometry.orbital_frame(eph.positions, eph.velocities)
    offset = p[0:3] + p[3:6] * tau + 0.5 * p[6:9] * tau**2
    rate = p[3:6] + p[6:9] * tau
    positions = eph.positions + np.einsum("mij,mi->mj", frame, offset)
    velocities = eph.velocities + np.einsum("mij,mi->mj", frame, rate)
    ta = att.times
    tau_a = (ta - geometry.reference_time)[:, None]
    position_a, velocity_a = eph.at(np.clip(ta, eph.times[0], eph.times[-1]))
    frame_a = geometry.orbital_frame(position_a, velocity_a)
    angles = p[9:12] + p[12:15] * tau_a + 0.5 * p[15:18] * tau_a**2
    rotation = Rotation.from_rotvec(np.einsum("mij,mi->mj", frame_a, angles)) * att.at(ta)
    quaternions = rotation.as_quat()
    quaternions *= np.sign(np.sum(quaternions * att.quaternions, axis=1))[:, None]  # keep the file's hemisphere
    eph_cov, att_cov = eph.covariances, att.covariances
    if covariance is not None and estimated is not None:
        c = np.asarray(covariance, dtype=float)
        if np.all(estimated[0:3]):
            eph_cov = np.einsum("mki,kl,mlj->mij", frame, c[0:3, 0:3], frame)
        if np.all(estimated[9:12]):
            to_orbit = frame_a @ rotation.as_matrix()
            body = np.einsum("mki,kl,mlj->mij", to_orbit, c[9:12, 9:12], to_orbit)
            xi = _xi(quaternions)
            att_cov = 0.25 * xi @ body @ np.transpose(xi, (0, 2, 1))
    return Ephemeris(eph.times, positions, velocities, eph_cov), Attitude(att.times, quaternions, att_cov)


def _number(value: float) -> str:
    return f"{value:.15e}"


def _rows(element: ET.Element, tag: str, values: NDArray[np.float64]) -> None:
    rows = element.findall(tag)
    if len(rows) != len(values):
        raise InputError(f"<{tag}> has {len(rows)} rows, the samples {len(values)}")
    for k, (row, numbers) in enumerate(zip(rows, values), 1):
        row.text = " ".join(_number(v) for v in (float(k), *numbers))


def _set(root: ET.Element, where: str, text: str, path: Path) -> None:
    found = root.find(where)
    if found is None:
        raise FileFormatError(f"missing <{where}>", path)
    found.text = text


def write_rpb(root: ET.Element, rpc: RPCCoefficients, path: Path, where: str = "RPB/IMAGE") -> None:
    """Set the RPB section's RPC00B fields (ERRBIAS / ERRRAND -1 when unknown) in an ISD tree."""
    fields = {
        "LINEOFFSET": rpc.line_offset,
        "LINESCALE": rpc.line_scale,
        "SAMPOFFSET": rpc.samp_offset,
        "SAMPSCALE": rpc.samp_scale,
        "LATOFFSET": rpc.lat_offset,
        "LATSCALE": rpc.lat_scale,
        "LONGOFFSET": rpc.lon_offset,
        "LONGSCALE": rpc.lon_scale,
        "HEIGHTOFFSET": rpc.height_offset,
        "HEIGHTSCALE": rpc.height_scale,
    }
    for name, value in fields.items():
        _set(root, f"{where}/{name}", _number(value), path)
    for name, value in (("ERRBIAS", rpc.err_bias), ("ERRRAND", rpc.err_rand)):
        element = root.find(f"{where}/{name}")
        if element is None:
            element = ET.SubElement(root.find(where), name)  # type: ignore[arg-type]
        element.text = "-1" if value is None else _number(value)
    for name, values in (
        ("LINENUMCOEF", rpc.line_num),
        ("LINEDENCOEF", rpc.line_den),
        ("SAMPNUMCOEF", rpc.samp_num),
        ("SAMPDENCOEF", rpc.samp_den),
    ):
        _set(root, f"{where}/{name}List/{name}", " ".join(_number(v) for v in values), path)


def write_adjusted_isd(
    source: str | Path, out: str | Path, ephemeris: Ephemeris, attitude: Attitude, rpc: RPCCoefficients | None = None
) -> Path:
    """The ISD `source` with its EPH and ATT rows replaced by `ephemeris` and `attitude` (same sample
    times: :func:`adjusted_samples`) and its RPB by `rpc`; everything else as in the file.

    Raises
    ------
    FileFormatError
        `source` is not an ISD with EPH and ATT lists (or an RPB section, when `rpc` is given).
    InputError
        The samples do not match the file's rows.
    """
    source, out = Path(source), Path(out)
    try:
        tree = ET.parse(source)
    except (ET.ParseError, OSError) as exc:
        raise FileFormatError(f"cannot read the ISD: {exc}", source) from exc
    root = tree.getroot()
    eph, att = root.find("EPH/EPHEMLISTList"), root.find("ATT/ATTLISTList")
    if root.tag != "isd" or eph is None or att is None:
        raise FileFormatError("not a DigitalGlobe ISD with EPH and ATT lists", source)
    eph_cov = np.zeros((len(ephemeris.times), 3, 3)) if ephemeris.covariances is None else ephemeris.covariances
    att_cov = np.zeros((len(attitude.times), 4, 4)) if attitude.covariances is None else attitude.covariances
    _rows(
        eph,
        "EPHEMLIST",
        np.column_stack(
            [ephemeris.positions, ephemeris.velocities, np.array([[c[i, j] for i, j in _UPPER3] for c in eph_cov])]
        ),
    )
    _rows(
        att,
        "ATTLIST",
        np.column_stack([attitude.quaternions, np.array([[c[i, j] for i, j in _UPPER4] for c in att_cov])]),
    )
    if rpc is not None:
        if root.find("RPB/IMAGE") is None:
            raise FileFormatError("the ISD has no RPB section to write the adjusted RPC into", source)
        write_rpb(root, rpc, source)
    tree.write(out, encoding="UTF-8", xml_declaration=True)
    return out


def _rebuild(parent: ET.Element, tag: str, values: NDArray[np.float64]) -> None:
    for row in parent.findall(tag):
        parent.remove(row)
    for k, numbers in enumerate(values, 1):
        ET.SubElement(parent, tag).text = " ".join(_number(v) for v in (float(k), *numbers))


def _interval(times: NDArray[np.float64], what: str) -> float:
    step = np.diff(times)
    if not np.allclose(step, step[0], rtol=0, atol=1e-9):
        raise InputError(f"{what} samples must be evenly spaced to be written as an ISD")
    return float(step[0])


def _time(epoch: np.datetime64, seconds: float) -> str:
    return str(epoch + np.timedelta64(round(seconds * 1e9), "ns")) + "Z"


def write_isd(
    template: str | Path,
    out: str | Path,
    geometry: PushbroomGeometry,
    rpc: RPCCoefficients,
    epoch: np.datetime64,
    parameter_covariance: NDArray[np.float64] | None = None,
) -> Path:
    """A pushbroom geometry as an ISD: `template`'s tree with its EPH, ATT, timing, camera and RPB replaced.

    The ephemeris times are seconds from `epoch` (EPH/STARTTIME), starting at 0, evenly spaced
    (as are the attitude's); the position and attitude blocks of `parameter_covariance` (18 x 18,
    orbital frame) become the samples' covariances (:func:`adjusted_samples`).

    Raises
    ------
    InputError
        Samples not evenly spaced, or an ephemeris that does not start at the epoch.
    FileFormatError
        `template` is not an ISD.
    """
    template, out = Path(template), Path(out)
    eph, att = geometry.ephemeris, geometry.attitude
    if abs(eph.times[0]) > 1e-9:
        raise InputError("the ephemeris must start at the epoch (time 0) to be written as an ISD")
    if parameter_covariance is not None:
        eph, att = adjusted_samples(
            geometry, np.zeros(N_PARAMETERS), parameter_covariance, np.ones(N_PARAMETERS, dtype=bool)
        )
    try:
        tree = ET.parse(template)
    except (ET.ParseError, OSError) as exc:
        raise FileFormatError(f"cannot read the template ISD: {exc}", template) from exc
    root = tree.getroot()
    if root.tag != "isd":
        raise FileFormatError("the template is not a DigitalGlobe ISD", template)
    eph_cov = np.zeros((len(eph.times), 3, 3)) if eph.covariances is None else eph.covariances
    att_cov = np.zeros((len(att.times), 4, 4)) if att.covariances is None else att.covariances
    for section, data, times, tag, columns in (
        (
            "EPH",
            eph,
            eph.times,
            "EPHEMLIST",
            np.column_stack([eph.positions, eph.velocities, [[c[i, j] for i, j in _UPPER3] for c in eph_cov]]),
        ),
        (
            "ATT",
            att,
            att.times,
            "ATTLIST",
            np.column_stack([att.quaternions, [[c[i, j] for i, j in _UPPER4] for c in att_cov]]),
        ),
    ):
        _set(root, f"{section}/STARTTIME", _time(epoch, float(times[0])), template)
        _set(root, f"{section}/NUMPOINTS", str(len(times)), template)
        _set(root, f"{section}/TIMEINTERVAL", _number(_interval(times, section)), template)
        parent = root.find(f"{section}/{tag}List")
        if parent is None:
            raise FileFormatError(f"missing <{section}/{tag}List>", template)
        _rebuild(parent, tag, columns)
    _set(root, "IMD/NUMROWS", str(geometry.n_lines), template)
    _set(root, "IMD/NUMCOLUMNS", str(geometry.camera.n_samples), template)
    _set(root, "IMD/IMAGE/FIRSTLINETIME", _time(epoch, geometry.first_line_time), template)
    _set(root, "IMD/IMAGE/AVGLINERATE", _number(geometry.line_rate), template)
    tlc = root.find("IMD/IMAGE/TLCLISTList")
    if tlc is not None:  # uniform timing: one entry, line 0 at 0 s
        for entry in tlc.findall("TLCLIST"):
            tlc.remove(entry)
        ET.SubElement(tlc, "TLCLIST").text = "0 0"
    camera = geometry.camera
    detector = "GEO/DETECTOR_MOUNTING/BAND_P/DETECTOR_ARRAY"
    _set(root, "GEO/PRINCIPAL_DISTANCE/PD", _number(camera.principal_distance), template)
    for name, value in (
        ("DETORIGINX", camera.origin_x),
        ("DETORIGINY", camera.origin_y),
        ("DETPITCH", camera.pitch),
        ("DETROTANGLE", np.degrees(camera.rotation_angle)),
    ):
        _set(root, f"{detector}/{name}", _number(value), template)
    for k, value in enumerate(camera.camera_to_body.as_quat(), 1):
        _set(root, f"GEO/CAMERA_ATTITUDE/QCS{k}", _number(value), template)
    for axis, value in zip("XYZ", camera.perspective_center):
        _set(root, f"GEO/PERSPECTIVE_CENTER/C{axis}", _number(value), template)
    for corner, (sx, sy) in zip(("UL", "UR", "LR", "LL"), ((-1, 1), (1, 1), (1, -1), (-1, -1))):
        _set(root, f"IMD/BAND_P/{corner}LON", _number(rpc.lon_offset + sx * rpc.lon_scale), template)
        _set(root, f"IMD/BAND_P/{corner}LAT", _number(rpc.lat_offset + sy * rpc.lat_scale), template)
        _set(root, f"IMD/BAND_P/{corner}HAE", _number(rpc.height_offset), template)
    write_rpb(root, rpc, template)
    tree.write(out, encoding="UTF-8", xml_declaration=True)
    return out
