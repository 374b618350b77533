"""Reader for DigitalGlobe (Maxar) ISD XML: the physical pushbroom model and the RPC of an image.

Sections used (the data README lists the fields):

* IMD: NUMROWS, NUMCOLUMNS, IMAGE/FIRSTLINETIME, AVGLINERATE, TLCLIST, view angles and GSD.
* EPH: STARTTIME, NUMPOINTS, TIMEINTERVAL, EPHEMLIST rows (index, X, Y, Z, VX, VY, VZ, six
  position-covariance terms XX XY XZ YY YZ ZZ), ECEF metres.
* ATT: the same header; ATTLIST rows (index, q1, q2, q3, q4, ten covariance terms of the upper
  triangle). q4 is the scalar part and the quaternion rotates body vectors into ECEF: the only
  one of the direction/frame choices under which the model agrees with the file's own RPC (the
  others miss by thousands of pixels; see the validation test).
* GEO: PRINCIPAL_DISTANCE/PD, OPTICAL_DISTORTION (POLYORDER <= 0 only), PERSPECTIVE_CENTER,
  CAMERA_ATTITUDE, DETECTOR_MOUNTING/BAND_P/DETECTOR_ARRAY (DETORIGINX, DETORIGINY, DETROTANGLE
  in degrees, DETPITCH), millimetres.
* RPB/IMAGE: RPC00B with ERRBIAS / ERRRAND.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from gtsam_mig.plumbing.errors import FileFormatError, InputError, MigError
from gtsam_mig.sensors.pushbroom import (
    N_PARAMETERS,
    Attitude,
    Corrections,
    Ephemeris,
    LinearArrayCamera,
    PushbroomGeometry,
    PushbroomModel,
)
from gtsam_mig.sensors.rpc import RPCCoefficients, RPCModel
from gtsam_mig.sensors.rpc_readers import accuracy_field

_UPPER3 = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
_UPPER4 = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3)]


@dataclass(frozen=True)
class DigitalGlobeImage:
    """An ISD file read: the physical model, the RPC and the facts a report needs.

    Attributes
    ----------
    geometry : PushbroomGeometry
    rpc : RPCModel or None
        The RPB section's RPC00B, when present.
    parameter_covariance : (18, 18)
        From the EPH position covariance and the ATT quaternion covariance at the image's middle
        line, in the orbital frame of the 18 parameters; velocity, acceleration, rates and
        attitude accelerations have no covariance in the file and get none.
    satellite : str
    view : dict
        MEAN in-track, cross-track and off-nadir view angles (deg), mean GSD (m).
    corners : (4, 3)
        IMD/BAND_P UL, UR, LR, LL longitude, latitude, HAE.
    path : str
    acquisition_time : numpy.datetime64, optional
        UTC of the image's middle line (IMD/IMAGE/FIRSTLINETIME + NUMROWS / 2 / AVGLINERATE):
        the time a temporal correlation model between images is evaluated at
        (:mod:`gtsam_mig.geometry.correlation`).
    """

    geometry: PushbroomGeometry
    rpc: RPCModel | None
    parameter_covariance: NDArray[np.float64]
    satellite: str
    view: dict[str, float]
    corners: NDArray[np.float64]
    path: str
    acquisition_time: np.datetime64 | None = None

    def model(self, corrections: Corrections | None = None) -> PushbroomModel:
        """The pushbroom model with the file's own covariance (and optionally other corrections)."""
        geometry = self.geometry if corrections is None else self.geometry.with_corrections(corrections)
        height = 0.0 if self.rpc is None else self.rpc.coefficients.height_offset
        return PushbroomModel(geometry, parameter_covariance=self.parameter_covariance, reference_height=height)

    @property
    def err_bias(self) -> float | None:
        return None if self.rpc is None else self.rpc.coefficients.err_bias

    @property
    def err_rand(self) -> float | None:
        return None if self.rpc is None else self.rpc.coefficients.err_rand


class _Reader:
    def __init__(self, path: Path):
        self.path = path
        try:
            self.root = ET.parse(path).getroot()
        except ET.ParseError as exc:
            raise FileFormatError(f"malformed or truncated XML: {exc}", path, exc.position[0]) from exc
        except OSError as exc:
            raise FileFormatError(f"cannot read the file: {exc}", path) from exc
        if self.root.tag != "isd":
            raise FileFormatError(f"not a DigitalGlobe ISD file (root element <{self.root.tag}>, expected <isd>)", path)

    def element(self, where: str) -> ET.Element:
        found = self.root.findall(where)
        if not found:
            raise FileFormatError(f"missing <{where}>", self.path)
        if len(found) > 1:
            raise FileFormatError(f"<{where}> appears {len(found)} times", self.path)
        return found[0]

    def text(self, where: str) -> str:
        value = self.element(where).text
        if value is None or not value.strip():
            raise FileFormatError(f"<{where}> is empty", self.path)
        return value.strip()

    def number(self, where: str) -> float:
        try:
            value = float(self.text(where))
        except ValueError:
            raise FileFormatError(f"<{where}> is not a number: {self.text(where)!r}", self.path) from None
        if not np.isfinite(value):
            raise FileFormatError(f"<{where}> is not finite", self.path)
        return value

    def count(self, where: str) -> int:
        """A positive whole number (NUMPOINTS, NUMROWS): 3.5 is refused, not truncated."""
        value = self.number(where)
        if value != round(value) or value < 1:
            raise FileFormatError(f"<{where}> must be a positive whole number, got {self.text(where)!r}", self.path)
        return int(value)

    def time(self, where: str) -> np.datetime64:
        try:
            return np.datetime64(self.text(where).rstrip("Z"), "ns")
        except ValueError:
            raise FileFormatError(f"<{where}> is not an ISO time: {self.text(where)!r}", self.path) from None

    def rows(self, where: str, tag: str, width: int, count: int) -> NDArray[np.float64]:
        elements = self.element(where).findall(tag)
        if len(elements) != count:
            raise FileFormatError(f"<{where}> has {len(elements)} <{tag}> rows, NUMPOINTS says {count}", self.path)
        try:
            rows = np.array([[float(v) for v in (e.text or "").split()] for e in elements])
        except ValueError:
            raise FileFormatError(f"<{where}>: a <{tag}> row is not numeric", self.path) from None
        if rows.ndim != 2 or rows.shape[1] != width:
            raise FileFormatError(f"<{where}>: every <{tag}> row needs {width} numbers", self.path)
        if not np.all(np.isfinite(rows)):
            raise FileFormatError(f"<{where}>: NaN or infinite values", self.path)
        if not np.array_equal(rows[:, 0], np.arange(1, count + 1)):
            raise FileFormatError(f"<{where}>: sample indices are not 1..{count}", self.path)
        return rows


def _seconds(a: np.datetime64, b: np.datetime64) -> float:
    return float((a - b) / np.timedelta64(1, "ns")) * 1e-9


def _symmetric(rows: NDArray[np.float64], pairs: list[tuple[int, int]], size: int) -> NDArray[np.float64]:
    out = np.zeros((len(rows), size, size))
    for k, (i, j) in enumerate(pairs):
        out[:, i, j] = out[:, j, i] = rows[:, k]
    return out


def read_rpb(reader: _Reader, where: str = "RPB/IMAGE") -> RPCCoefficients:
    """The RPC00B of an ISD (or standalone RPB-as-XML) section."""
    def coefficients(name: str) -> NDArray[np.float64]:
        text = reader.text(f"{where}/{name}List/{name}")
        try:
            values = np.array([float(v) for v in text.split()])
        except ValueError:
            raise FileFormatError(f"<{name}> is not numeric", reader.path) from None
        if len(values) != 20:
            raise FileFormatError(f"<{name}> needs 20 coefficients, has {len(values)}", reader.path)
        return values

    def error(name: str) -> float | None:
        found = reader.root.findall(f"{where}/{name}")
        if len(found) > 1:
            raise FileFormatError(f"<{where}/{name}> appears {len(found)} times", reader.path)
        # absent or -1: unknown; empty or not a number: malformed (as read_rpc says it)
        return accuracy_field(None if not found else found[0].text or "", name, reader.path)

    fields = {
        "line_num": coefficients("LINENUMCOEF"), "line_den": coefficients("LINEDENCOEF"),
        "samp_num": coefficients("SAMPNUMCOEF"), "samp_den": coefficients("SAMPDENCOEF"),
        "line_offset": reader.number(f"{where}/LINEOFFSET"), "line_scale": reader.number(f"{where}/LINESCALE"),
        "samp_offset": reader.number(f"{where}/SAMPOFFSET"), "samp_scale": reader.number(f"{where}/SAMPSCALE"),
        "lat_offset": reader.number(f"{where}/LATOFFSET"), "lat_scale": reader.number(f"{where}/LATSCALE"),
        "lon_offset": reader.number(f"{where}/LONGOFFSET"), "lon_scale": reader.number(f"{where}/LONGSCALE"),
        "height_offset": reader.number(f"{where}/HEIGHTOFFSET"), "height_scale": reader.number(f"{where}/HEIGHTSCALE"),
        "err_bias": error("ERRBIAS"), "err_rand": error("ERRRAND"),
    }
    try:
        return RPCCoefficients(**fields)
    except InputError as exc:  # e.g. all-zero coefficients, a zero scale
        raise FileFormatError(str(exc), reader.path) from exc


def read_digitalglobe_isd(path: str | Path, corrections: Corrections = Corrections()) -> DigitalGlobeImage:
    """Read a DigitalGlobe ISD XML file.

    Raises
    ------
    FileFormatError
        Malformed or truncated XML, a missing section or field, rows that disagree with
        NUMPOINTS, non-numeric values, non-unit quaternions, image lines outside the
        ephemeris/attitude span, non-uniform line timing, optical distortion polynomials.
    """
    path = Path(path)
    r = _Reader(path)
    epoch = r.time("EPH/STARTTIME")

    n_eph = r.count("EPH/NUMPOINTS")
    eph = r.rows("EPH/EPHEMLISTList", "EPHEMLIST", 13, n_eph)
    att_start = _seconds(r.time("ATT/STARTTIME"), epoch)
    n_att = r.count("ATT/NUMPOINTS")
    att = r.rows("ATT/ATTLISTList", "ATTLIST", 15, n_att)
    eph_dt, att_dt = r.number("EPH/TIMEINTERVAL"), r.number("ATT/TIMEINTERVAL")

    lines, samples = r.count("IMD/NUMROWS"), r.count("IMD/NUMCOLUMNS")
    first = _seconds(r.time("IMD/IMAGE/FIRSTLINETIME"), epoch)
    rate = r.number("IMD/IMAGE/AVGLINERATE")
    if rate <= 0:
        raise FileFormatError(f"<IMD/IMAGE/AVGLINERATE> must be positive (lines per second), got {rate:g}", path)
    tlc = r.root.find("IMD/IMAGE/TLCLISTList")
    if tlc is not None:
        for k, entry in enumerate(tlc.findall("TLCLIST"), 1):
            try:
                line, seconds = (float(v) for v in (entry.text or "").split())
            except ValueError:
                raise FileFormatError(f"<TLCLIST> {k} needs two numbers (line, seconds), got {entry.text!r}", path) from None
            if not (np.isfinite(line) and np.isfinite(seconds)) or abs(seconds - line / rate) > 1e-6:
                raise FileFormatError(
                    f"non-uniform line timing (TLC line {line:g} at {seconds:.6f} s, AVGLINERATE gives {line / rate:.6f} s) "
                    "is not supported", path)

    if int(r.number("GEO/OPTICAL_DISTORTION/POLYORDER")) > 0:
        raise FileFormatError("optical distortion polynomials (POLYORDER > 0) are not supported", path)
    detector = "GEO/DETECTOR_MOUNTING/BAND_P/DETECTOR_ARRAY"
    quaternion = np.array([r.number(f"GEO/CAMERA_ATTITUDE/QCS{k}") for k in range(1, 5)])
    if abs(np.linalg.norm(quaternion) - 1.0) > 1e-6:
        raise FileFormatError(
            f"<GEO/CAMERA_ATTITUDE> QCS1..4 is not a unit quaternion (norm {np.linalg.norm(quaternion):.9f})", path
        )
    centre = np.array([r.number(f"GEO/PERSPECTIVE_CENTER/C{a}") for a in "XYZ"])
    try:
        camera = LinearArrayCamera(
            principal_distance=r.number("GEO/PRINCIPAL_DISTANCE/PD"),
            origin_x=r.number(f"{detector}/DETORIGINX"),
            origin_y=r.number(f"{detector}/DETORIGINY"),
            pitch=r.number(f"{detector}/DETPITCH"),
            n_samples=samples,
            rotation_angle=np.radians(r.number(f"{detector}/DETROTANGLE")),
            camera_to_body=Rotation.from_quat(quaternion),
            perspective_center=centre,
        )
        ephemeris = Ephemeris((eph[:, 0] - 1) * eph_dt, eph[:, 1:4], eph[:, 4:7], _symmetric(eph[:, 7:13], _UPPER3, 3))
        attitude = Attitude(att_start + (att[:, 0] - 1) * att_dt, att[:, 1:5], _symmetric(att[:, 5:15], _UPPER4, 4))
        geometry = PushbroomGeometry(ephemeris, attitude, camera, first, rate, lines, corrections=corrections, name=path.name)
    except MigError as exc:
        raise FileFormatError(str(exc), path) from exc

    rpc = RPCModel(read_rpb(r), name=path.name) if r.root.find("RPB/IMAGE") is not None else None
    band = "IMD/BAND_P"
    corners = np.array([[r.number(f"{band}/{c}LON"), r.number(f"{band}/{c}LAT"), r.number(f"{band}/{c}HAE")] for c in ("UL", "UR", "LR", "LL")])
    view = {key: r.number(f"IMD/IMAGE/MEAN{key.upper()}") for key in ("InTrackViewAngle", "CrossTrackViewAngle", "OffNadirViewAngle")}
    view["GSD"] = r.number("IMD/IMAGE/MEANCOLLECTEDGSD")
    return DigitalGlobeImage(
        geometry=geometry,
        rpc=rpc,
        parameter_covariance=_parameter_covariance(geometry),
        satellite=r.text("IMD/IMAGE/SATID"),
        view=view,
        corners=corners,
        path=str(path),
        acquisition_time=r.time("IMD/IMAGE/FIRSTLINETIME") + np.timedelta64(round(lines / 2 / rate * 1e9), "ns"),
    )


def _parameter_covariance(geometry: PushbroomGeometry) -> NDArray[np.float64]:
    """C_p of the 18 parameters from the file's EPH and ATT covariances at the middle line."""
    t = geometry.reference_time
    position, velocity = geometry.ephemeris.at(np.array([t]))
    frame = geometry.orbital_frame(position, velocity)[0]  # rows a, c, r
    covariance = np.zeros((N_PARAMETERS, N_PARAMETERS))
    position_cov = geometry.ephemeris.covariance_at(t)
    if position_cov is not None:
        covariance[0:3, 0:3] = frame @ position_cov @ frame.T
    angle_cov = geometry.attitude.angle_covariance_at(t)
    if angle_cov is not None:
        body = geometry.attitude.at(np.array([t])).as_matrix()[0]
        to_orbit = frame @ body  # a body-frame rotation vector expressed on the orbital axes
        covariance[9:12, 9:12] = to_orbit @ angle_cov @ to_orbit.T
    return 0.5 * (covariance + covariance.T)
