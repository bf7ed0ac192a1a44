"""An instrument calibration (``instrument.json``, docs/calibration.md) loaded and applied.

``dzc calibrate`` (:mod:`dzc.calibrate`) writes the file; :func:`load_instrument` reads and
checks it; the solver applies what is determined in it:

* **tiltmeter**: the readings ``r = C·(t·ex, t·ey) + zero`` (C = ``tiltmeter.matrix``) are
  turned back into tilt components along the image axes, ``C⁻¹·r``; the zero offset ``C⁻¹·zero``
  stays fixed in the instrument, so the pairs' half differences remove it as before;
* **encoder**: the eccentricity ``a·cos R + b·sin R`` is removed from ROTATANG;
* **camera**: each frame's stars are corrected with the fixed camera model
  (:class:`dzc.camera.CameraModel`) and the frame fits the model's ``plate_model`` (fewer
  parameters);
* **reference**: the constant latitude and longitude biases found at a reference station are
  removed from Φ and Λ, their σ added in quadrature.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DzcError

#: the ``format`` of an instrument file and the newest ``format_version`` this dzc reads
FORMAT = "dzc-instrument"
FORMAT_VERSION = 1
#: the blocks that can be applied, in the order the result lists them
BLOCKS = ("tiltmeter", "encoder", "camera", "reference")


@dataclass
class Instrument:
    """What an instrument file says, ready to apply (None: a block not determined or absent)."""

    path: Path
    sha256: str
    doc: dict = field(repr=False)
    tilt_matrix: np.ndarray | None = None        # C: reading = C · (t·ex, t·ey) + zero
    encoder_ab_arcsec: tuple[float, float] | None = None   # ROTATANG − turn − offset = a·cos R + b·sin R
    camera: object | None = None                  # dzc.camera.CameraModel
    bias_lat_arcsec: float | None = None          # measured − true at the reference station
    bias_lon_arcsec: float | None = None          # as arc (Λ·cos Φ)
    sigma_bias_lat_arcsec: float = 0.0
    sigma_bias_lon_arcsec: float = 0.0
    tilt_rel_sigma: float = 0.0                   # σ of the calibrated tilt per unit tilt (scales and angle)

    @property
    def applied(self) -> list[str]:
        have = {"tiltmeter": self.tilt_matrix is not None, "encoder": self.encoder_ab_arcsec is not None,
                "camera": self.camera is not None, "reference": self.bias_lat_arcsec is not None}
        return [b for b in BLOCKS if have[b]]

    # ---------------------------------------------------------------- corrections
    def tilt(self, tx_arcsec: float, ty_arcsec: float) -> tuple[float, float]:
        """The readings as components along the image axes: C⁻¹ · (TILTX, TILTY)."""
        v = np.linalg.solve(self.tilt_matrix, [tx_arcsec, ty_arcsec])
        return float(v[0]), float(v[1])

    def rotation_deg(self, rotatang_deg: float) -> float:
        """ROTATANG without the encoder's eccentricity."""
        a, b = self.encoder_ab_arcsec
        r = math.radians(rotatang_deg)
        return float(rotatang_deg - (a * math.cos(r) + b * math.sin(r)) / 3600.0)

    def apply_to_frame(self, info):
        """A :class:`dzc.frames.FrameInfo` with the tilt readings and ROTATANG corrected."""
        kw = {}
        if self.tilt_matrix is not None and info.has_tilt:
            kw["tilt_x_arcsec"], kw["tilt_y_arcsec"] = self.tilt(info.tilt_x_arcsec, info.tilt_y_arcsec)
        if self.encoder_ab_arcsec is not None and info.rotation_deg is not None:
            kw["rotation_deg"] = self.rotation_deg(info.rotation_deg)
        return dataclasses.replace(info, **kw) if kw else info

    def tilt_sigma_arcsec(self, tilt_arcsec: float) -> float:
        """σ per axis that the calibration's own uncertainty adds to a tilt correction of this
        size: |t|·√((σ_sx² + σ_sy²)/2 + σ_α²) (not reduced by averaging)."""
        return abs(tilt_arcsec) * self.tilt_rel_sigma if self.tilt_matrix is not None else 0.0

    def position(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """Φ, Λ without the reference station's biases."""
        if self.bias_lat_arcsec is None:
            return lat_deg, lon_deg
        lat = lat_deg - self.bias_lat_arcsec / 3600.0
        return lat, lon_deg - self.bias_lon_arcsec / 3600.0 / math.cos(math.radians(lat))

    # ---------------------------------------------------------------- record
    def changes(self) -> dict:
        """What applying the file changes, in words (the result's ``instrument_calibration.changes``)."""
        out = {}
        t = self.doc.get("tiltmeter") or {}
        if self.tilt_matrix is not None:
            sx, sy, sa = (t.get(k) for k in ("scale_x", "scale_y", "axes_angle_deg"))
            if _finite(sx, sy, sa):
                how = f"scale_x {sx:.4f}, scale_y {sy:.4f}, axes {sa:+.3f} deg"
            else:   # (a file written by hand or another program: the matrix is what is required)
                how = "matrix " + ", ".join(f"{v:.4f}" for v in self.tilt_matrix.ravel())
            out["tiltmeter"] = f"readings turned into image-axis tilts with matrix⁻¹ ({how})"
        if self.encoder_ab_arcsec is not None:
            e = self.doc["encoder"]
            ecc, phase = e.get("eccentricity_arcsec"), e.get("eccentricity_phase_deg")
            a, b = self.encoder_ab_arcsec
            how = (f"{ecc:.1f}\" at phase {phase:.1f} deg" if _finite(ecc, phase) else f"a {a:+.1f}\", b {b:+.1f}\"")
            out["encoder"] = f"ROTATANG eccentricity removed ({how})"
        if self.camera is not None:
            mc = self.doc["camera"].get("max_correction_px")
            out["camera"] = ("stars corrected with the fixed camera model" + (f" (max {mc:.3f} px)" if _finite(mc) else "")
                             + f"; each frame fits the {self.camera.plate_model} model")
        if self.bias_lat_arcsec is not None:
            out["reference"] = (f"latitude bias {self.bias_lat_arcsec:+.3f}\" and longitude bias {self.bias_lon_arcsec:+.3f}\" "
                                "removed (reference station)")
        return out

    def record(self) -> dict:
        """The result's ``instrument_calibration`` block (docs/result.md)."""
        return {"file": str(self.path), "sha256": self.sha256, "created_utc": self.doc.get("created_utc"),
                "applied": self.applied, "changes": self.changes()}


def read_instrument_doc(path) -> dict:
    """The JSON of an instrument file, checked for its format; :class:`DzcError` (one line
    naming the file) otherwise."""
    return _read_doc(path)[0]


def _read_doc(path) -> tuple[dict, str]:
    """:func:`read_instrument_doc` and the sha256 of the same bytes (read once)."""
    path = Path(path)
    if not path.is_file():
        raise DzcError("instrument file: no such file", path)
    try:
        raw = path.read_bytes()
        doc = json.loads(raw.decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DzcError(f"instrument file: not JSON ({str(exc).splitlines()[0]})", path) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise DzcError(f"not an instrument file (its \"format\" is not {FORMAT!r}; write one with 'dzc calibrate')", path)
    v = doc.get("format_version")
    if not isinstance(v, int) or v > FORMAT_VERSION or v < 1:
        raise DzcError(f"instrument file format_version {v!r}: this dzc reads up to {FORMAT_VERSION}", path)
    return doc, hashlib.sha256(raw).hexdigest()


def _block(doc: dict, name: str) -> dict | None:
    b = doc.get(name)
    return b if isinstance(b, dict) and b.get("determined") else None


def _finite(*vals) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vals)


def load_instrument(path) -> Instrument:
    """Read ``instrument.json`` (docs/calibration.md); a determined block with bad values is
    refused in one line naming the file and the block."""
    path = Path(path)
    doc, sha256 = _read_doc(path)
    ins = Instrument(path=path, sha256=sha256, doc=doc)
    if (t := _block(doc, "tiltmeter")) is not None:
        C = np.asarray(t.get("matrix"), dtype=float) if t.get("matrix") is not None else None
        if C is None or C.shape != (2, 2) or not np.all(np.isfinite(C)) or abs(np.linalg.det(C)) < 0.25:
            raise DzcError("instrument file: tiltmeter.matrix must be an invertible 2 x 2 matrix near the identity", path)
        ins.tilt_matrix = C
        sx, sy, sa = (t.get(k) for k in ("sigma_scale_x", "sigma_scale_y", "sigma_axes_angle_deg"))
        if _finite(sx, sy, sa):
            ins.tilt_rel_sigma = math.sqrt((sx * sx + sy * sy) / 2.0 + math.radians(sa) ** 2)
    if (e := _block(doc, "encoder")) is not None:
        ab = (e.get("a_arcsec"), e.get("b_arcsec"))
        if not _finite(*ab):
            raise DzcError("instrument file: encoder.a_arcsec and encoder.b_arcsec must be numbers", path)
        ins.encoder_ab_arcsec = (float(ab[0]), float(ab[1]))
    if (c := _block(doc, "camera")) is not None:
        from .camera import CameraModel

        try:
            ins.camera = CameraModel.from_dict(c)
        except (KeyError, TypeError, ValueError, DzcError) as exc:
            why = exc.message if isinstance(exc, DzcError) else str(exc)
            raise DzcError(f"instrument file: camera block is incomplete or wrong ({why})", path) from None
    if (r := _block(doc, "reference")) is not None:
        vals = (r.get("bias_latitude_arcsec"), r.get("bias_longitude_arcsec"))
        if not _finite(*vals):
            raise DzcError("instrument file: reference biases must be numbers", path)
        ins.bias_lat_arcsec, ins.bias_lon_arcsec = float(vals[0]), float(vals[1])
        ins.sigma_bias_lat_arcsec = float(r.get("sigma_bias_latitude_arcsec") or 0.0)
        ins.sigma_bias_lon_arcsec = float(r.get("sigma_bias_longitude_arcsec") or 0.0)
    return ins


def check_frames_fit(ins: Instrument, shape_yx: tuple[int, int], where) -> None:
    """Refuse (one line) an instrument file made for another sensor size."""
    nx, ny = (ins.doc.get("instrument") or {}).get("sensor_nx_px"), (ins.doc.get("instrument") or {}).get("sensor_ny_px")
    if nx is not None and ny is not None and (int(ny), int(nx)) != tuple(shape_yx):
        raise DzcError(f"instrument file is for a {nx} x {ny} px sensor but the frames are {shape_yx[1]} x {shape_yx[0]} px",
                       where)
