"""The session report: one self-contained HTML file with the figures an analyst needs.

``write_report(result, "report.html")`` turns a result dictionary (the JSON of
``docs/result.md``, as written by ``dzc solve``) into a single HTML file: every figure is an
embedded base-64 PNG, the style sheet is inline, there is no script and no link to anything
outside the file, so it opens offline in any browser and can be mailed as it is.

Contents (see ``docs/report.md``):

* a summary table: Φ, Λ (astronomical; mean of the pairs and the joint adjustment), ξ, η
  with σ, pairs used, catalogue, software;
* warnings;
* the per-pair solutions with the session mean and its σ ellipse (paper 000, fig. 7);
* the per-pair solutions against time, with the ±σ band of the mean;
* stars per frame (detected / identified / filled) and the plate rms per frame;
* each frame's star field (identified / unidentified / filled stars);
* the plate residual vectors of all frames, turned from the sky (east, north) into each
  frame's sensor axes so that a distortion fixed to the sensor adds up over the frames;
* the tilt readings over the session;
* the filled points of cloudy frames (paper 001, fig. 7);
* the approximate-position study when one was run (paper 000, fig. 8);
* with ``instrument=`` (``dzc report … --instrument instrument.json``) the instrument
  calibration of ``dzc calibrate`` (docs/calibration.md): whether the result was solved with it
  (the sha256 of the file against ``instrument_calibration.sha256``), its estimates with σ, what
  it could not determine, its sessions, and the figures of its diagnostics (tiltmeter readings
  against the astrometric tilt, the camera's residual field on the sensor, encoder residuals,
  the axis pixel over time);
* tables of the frames and the pairs, and the processing settings.

Given an instrument calibration instead of a result (recognised by ``"format":
"dzc-instrument"``), ``write_report`` writes the calibration's report alone.

Residuals are those stored in ``result.json`` (docs/result.md): plate model − catalogue (the
plate model's sky position of the measured pixel minus the catalogue position), along (east,
north), in arcsec.

Pixel coordinates follow dzc's convention (origin 0 = centre of the first pixel, x = column,
y = row); the star-field plots draw row 0 at the bottom, as FITS viewers (ds9) do.

Figures are drawn with matplotlib's Agg canvas (no display needed, no global pyplot state).
"""
from __future__ import annotations

import base64
import hashlib
import html
import io
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ._io import atomic_write_bytes
from .errors import DzcError, ReportError
from .geometry import east_arc_arcsec
from .instrument import FORMAT as INSTRUMENT_FORMAT, FORMAT_VERSION as INSTRUMENT_FORMAT_VERSION

__all__ = [
    "ReportError",
    "ReportFigure",
    "CalibrationSection",
    "load_result",
    "load_instrument",
    "is_instrument",
    "is_instrument_file",
    "build_figures",
    "build_calibration_figures",
    "build_calibration_section",
    "render_html",
    "render_calibration_html",
    "write_report",
    "format_dms",
]

#: resolution of the embedded figures
DPI = 96

#: keys a result dictionary must have for a report (docs/result.md)
REQUIRED_KEYS = ("astronomical_latitude_deg", "astronomical_longitude_deg",
                 "sigma_latitude_arcsec", "sigma_longitude_arcsec")

_KIND_STYLE = {
    # kind: (label, marker, face colour, edge colour, size)
    "identified": ("identified", "o", "none", "#1a7f37", 22),
    "unidentified": ("not identified", "x", "#8c8c8c", "#8c8c8c", 12),
    "filled": ("filled (from neighbours)", "s", "none", "#d9480f", 26),
}


@dataclass
class ReportFigure:
    """One figure of the report.

    ``name`` is the file stem of the PNG export (``pairs`` → ``pairs.png``), ``png`` the
    encoded image, ``caption`` the HTML sentence that says how to read it.
    """

    name: str
    title: str
    caption: str
    png: bytes
    width_px: int = 0
    height_px: int = 0


@dataclass
class _Notes:
    """Sections without a figure (nothing to plot) and why."""

    items: list[tuple[str, str]] = field(default_factory=list)

    def add(self, title: str, text: str) -> None:
        self.items.append((title, text))


# ------------------------------------------------------------------------------------------
# reading and small helpers
# ------------------------------------------------------------------------------------------

def _read_json(path: str | os.PathLike, *, missing: str, expected: str) -> tuple[Any, bytes]:
    """The parsed JSON of a file and its bytes; :class:`ReportError` naming the file when it is
    missing (``missing``: the message), a folder, not text or not JSON (``expected``: what it
    should have been, e.g. "a result.json written by 'dzc solve'")."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ReportError(missing, path=p) from None
    except IsADirectoryError:
        raise ReportError(f"is a folder, expected {expected}", path=p) from None
    except OSError as exc:
        raise ReportError(f"cannot read: {exc.strerror or exc}", path=p) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ReportError(f"not a text (JSON) file; expected {expected}", path=p) from None
    try:
        return json.loads(text), raw
    except json.JSONDecodeError as exc:
        raise ReportError(f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})", path=p) from None


def load_result(path: str | os.PathLike) -> dict:
    """Read a ``result.json`` (docs/result.md); raise :class:`ReportError` naming the file."""
    p = Path(path)
    result, _ = _read_json(p, missing="no such result file", expected="a result.json written by 'dzc solve'")
    _check_result(result, p)
    return result


def _check_result(result: Any, path: str | os.PathLike | None) -> None:
    if not isinstance(result, dict):
        raise ReportError("not a dzc result (expected a JSON object, see docs/result.md)", path=path)
    if result.get("format") == INSTRUMENT_FORMAT:
        raise ReportError("is an instrument calibration (dzc calibrate), not a result: give it with "
                          "--instrument, or alone for a calibration report", path=path)
    missing = [k for k in REQUIRED_KEYS if k not in result]
    if missing:
        raise ReportError(f"not a dzc result: missing {', '.join(missing)} (see docs/result.md)", path=path)
    for key in REQUIRED_KEYS:
        if not _is_number(result[key]):
            raise ReportError(f"{key} is not a number: {result[key]!r}", path=path)
    for key in ("pairs", "frames", "warnings"):
        if key in result and result[key] is not None and not isinstance(result[key], list):
            raise ReportError(f"'{key}' should be a list", path=path)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _num(v: Any, default: float = math.nan) -> float:
    """``v`` as a float; ``default`` for ``None``/missing/non-numbers."""
    if isinstance(v, bool) or v is None:
        return default
    try:
        return float(v)
    except (TypeError, ValueError):
        return default


def format_dms(angle_deg: float, *, decimals: int = 3, sign: bool = True) -> str:
    """``34.316`` → ``+34°18′57.600″`` (arcsec with ``decimals`` decimals)."""
    if not math.isfinite(angle_deg):
        return "—"
    s = "-" if angle_deg < 0 else ("+" if sign else "")
    total = round(abs(angle_deg) * 3600.0, decimals)
    d = int(total // 3600)
    m = int((total - 3600 * d) // 60)
    sec = total - 3600 * d - 60 * m
    width = 3 + decimals if decimals else 2
    return f"{s}{d}°{m:02d}′{sec:0{width}.{decimals}f}″"


def _fmt(v: Any, fmt: str = ".3f", unit: str = "") -> str:
    x = _num(v)
    if not math.isfinite(x):
        return "—"
    return f"{x:{fmt}}{unit}"


def _short(name: str) -> str:
    """A short label for a frame file name: the stem without folders."""
    stem = Path(str(name)).name
    for ext in (".fits.fz", ".fits.gz", ".fits", ".fit", ".fts"):
        if stem.lower().endswith(ext):
            return stem[: -len(ext)]
    return stem


def _frames(result: dict) -> list[dict]:
    return [f for f in (result.get("frames") or []) if isinstance(f, dict)]


def _pairs(result: dict) -> list[dict]:
    return [p for p in (result.get("pairs") or []) if isinstance(p, dict)]


def _stars(frame: dict) -> dict[str, np.ndarray]:
    """The columnar star table of a frame as float/str arrays (empty when absent)."""
    st = frame.get("stars") or {}
    x = np.asarray(st.get("x_px") or [], dtype=float)
    n = x.size
    y = np.asarray(st.get("y_px") or [], dtype=float)

    def col(key: str) -> np.ndarray:
        v = st.get(key)
        if v is None or len(v) != n:
            return np.full(n, np.nan)
        return np.array([np.nan if e is None else e for e in v], dtype=float)

    kind = st.get("kind") or []
    kind = np.array([str(k) for k in kind]) if len(kind) == n else np.full(n, "identified")
    if y.size != n:
        x = y = np.zeros(0)
        kind = np.zeros(0, dtype=str)
        n = 0
    return {"x": x, "y": y, "kind": kind,
            "east_arcsec": col("residual_x_arcsec"), "north_arcsec": col("residual_y_arcsec")}


def _sensor_extent(result: dict, frames: list[dict]) -> tuple[float, float]:
    """Sensor width, height in pixels: from the result if it says, else from the stars."""
    for src in [result.get("sensor") or {}] + frames:
        if not isinstance(src, dict):
            continue
        w = _num(src.get("naxis1", src.get("width_px")))
        h = _num(src.get("naxis2", src.get("height_px")))
        if math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0:
            return w, h
    xmax = ymax = 0.0
    for f in frames:
        s = _stars(f)
        if s["x"].size:
            xmax = max(xmax, float(np.nanmax(s["x"])))
            ymax = max(ymax, float(np.nanmax(s["y"])))
    # round up to a "sensor-like" size: the next multiple of 256 px beyond the last pixel's edge
    nice = lambda v: max(256.0, 256.0 * math.ceil((v + 0.5) / 256.0 - 0.01))  # noqa: E731
    return nice(xmax), nice(ymax)


def _figure(width_in: float, height_in: float):
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _encode(fig) -> tuple[bytes, int, int]:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    w, h = fig.canvas.get_width_height()
    return buf.getvalue(), int(w), int(h)


def _make(name: str, title: str, caption: str, fig) -> ReportFigure:
    png, w, h = _encode(fig)
    return ReportFigure(name=name, title=title, caption=caption, png=png, width_px=w, height_px=h)


# ------------------------------------------------------------------------------------------
# the figures
# ------------------------------------------------------------------------------------------

def _pair_offset_arcsec(pair: dict, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    """(east, north) offset of a pair's solution from (Φ, Λ) in arcsec: ((Λᵢ − Λ)·cos Φ, Φᵢ − Φ)."""
    la, lo = _num(pair.get("astronomical_latitude_deg")), _num(pair.get("astronomical_longitude_deg"))
    return float(east_arc_arcsec(lo, lon0_deg, lat0_deg)), (la - lat0_deg) * 3600.0


def _pair_offsets_arcsec(result: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Per-pair (east, north) offsets from the session mean in arcsec, and used flags.

    east = (Λ_pair − Λ)·cos Φ, north = Φ_pair − Φ (docs/result.md: σ of Λ is east–west arc).
    """
    lat0 = float(result["astronomical_latitude_deg"])
    lon0 = float(result["astronomical_longitude_deg"])
    number = {str(f.get("file")): i + 1 for i, f in enumerate(_frames(result))}
    east, north, used, labels = [], [], [], []
    for p in _pairs(result):
        e, n = _pair_offset_arcsec(p, lat0, lon0)
        if not (math.isfinite(e) and math.isfinite(n)):
            continue
        east.append(e)
        north.append(n)
        used.append(bool(p.get("used", True)))
        fr = [str(f) for f in (p.get("frames") or [])][:2]
        labels.append("+".join(str(number[f]) if f in number else _short(f) for f in fr))
    return np.array(east), np.array(north), np.array(used, dtype=bool), labels


def _ellipse_points(cov: np.ndarray, n: int = 181) -> np.ndarray:
    """Points (n, 2) of the 1σ ellipse of a 2×2 covariance matrix (centred at 0)."""
    vals, vecs = np.linalg.eigh(cov)
    vals = np.clip(vals, 0.0, None)
    t = np.linspace(0.0, 2.0 * np.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)])
    return (vecs @ (np.sqrt(vals)[:, None] * circle)).T


def _fig_pairs(result: dict) -> ReportFigure | None:
    east, north, used, labels = _pair_offsets_arcsec(result)
    if east.size == 0:
        return None
    lat0 = float(result["astronomical_latitude_deg"])
    lon0 = float(result["astronomical_longitude_deg"])
    s_lat = _num(result.get("sigma_latitude_arcsec"), 0.0)
    s_lon = _num(result.get("sigma_longitude_arcsec"), 0.0)

    fig = _figure(7.0, 7.3)
    ax = fig.add_subplot(1, 1, 1)
    if used.any():
        ax.scatter(east[used], north[used], s=36, color="#1f6feb", zorder=3, label=f"pair used ({used.sum()})")
    if (~used).any():
        ax.scatter(east[~used], north[~used], s=40, marker="x", color="#cf222e", zorder=3,
                   label=f"pair rejected ({(~used).sum()})")
    for e, n_, lab in zip(east, north, labels):
        ax.annotate(lab, (e, n_), xytext=(4, 3), textcoords="offset points", fontsize=7, color="#57606a")

    # σ ellipse of the session mean (the honest σ of result.json) ...
    el = _ellipse_points(np.diag([s_lon**2, s_lat**2]))
    ax.plot(el[:, 0], el[:, 1], color="#1a7f37", lw=2.0, label=f"σ of the mean (1σ: {s_lat:.3f}″ N, {s_lon:.3f}″ E)")
    # ... and the scatter ellipse of one pair (covariance of the used pairs), which shows correlation
    if used.sum() >= 3:
        cov = np.cov(np.stack([east[used], north[used]]))
        el2 = _ellipse_points(cov)
        e_mean, n_mean = east[used].mean(), north[used].mean()
        ax.plot(el2[:, 0] + e_mean, el2[:, 1] + n_mean, color="#1f6feb", lw=1.0, ls="--",
                label="scatter of one pair (1σ)")
    ax.scatter([0.0], [0.0], marker="+", s=160, color="#1a7f37", lw=2.0, zorder=4, label="session mean")

    joint = _joint_solution(result)
    if joint is not None:
        je, jn = _pair_offset_arcsec(joint, lat0, lon0)
        ax.scatter([je], [jn], marker="D", s=40, facecolor="none", edgecolor="#8250df", lw=1.5, zorder=4,
                   label="joint adjustment")

    span = max(np.max(np.abs(np.r_[east, north])), 2.5 * max(s_lat, s_lon), 1e-3) * 1.25
    ax.set_xlim(-span, span)
    ax.set_ylim(-span, span)
    ax.set_aspect("equal")
    ax.axhline(0, color="#d0d7de", lw=0.8, zorder=0)
    ax.axvline(0, color="#d0d7de", lw=0.8, zorder=0)
    ax.grid(True, color="#eaeef2", lw=0.6)
    ax.set_xlabel("longitude − Λ, as arc east: (Λᵢ − Λ)·cos Φ  [arcsec]")
    ax.set_ylabel("latitude − Φ: Φᵢ − Φ  [arcsec]")
    ax.set_title(f"Opposite-pair solutions around Φ = {lat0:.6f}°, Λ = {lon0:.6f}°", fontsize=10)
    ax.legend(fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, -0.11), ncol=2, frameon=False)
    fig.tight_layout()
    caption = ("Each point is the plumb-line direction from one opposite pair of frames (0° and 180°, "
               "45° and 225°, …; labels are the two frames' numbers, as in the frames table), relative to "
               "the session mean "
               "(paper 000, fig. 7, drawn as offsets in arcseconds). The solid ellipse is the 1σ "
               "uncertainty of the mean reported in the summary; the dashed ellipse is the scatter "
               "of a single pair. A pair far outside the cloud points to a bad frame.")
    return _make("pairs", "Per-pair solutions and the session mean", caption, fig)


def _wrap_deg_for_display(value_deg: float, decimals: int = 2) -> str:
    """An angle rounded to ``decimals`` decimals, then wrapped to [0, 360): ``359.999`` → ``"0.00"``,
    ``-0.001`` → ``"0.00"``, ``180`` → ``"180.00"`` (no unit; ``"—"`` when not a number).

    Rounding first is what keeps ``360.00`` (and ``-0.00``) out of the tables.
    """
    v = _num(value_deg)
    if not math.isfinite(v):
        return "—"
    wrapped = round(round(v, decimals) % 360.0, decimals)
    if wrapped >= 360.0:
        wrapped -= 360.0
    return f"{wrapped + 0.0:.{decimals}f}"  # + 0.0 turns -0.0 into 0.0


def _rot_label(rot: float) -> str:
    """An encoder reading rounded to whole degrees in [0°, 360°) (359.99° → 0°)."""
    return f"{_wrap_deg_for_display(rot, 0)}°" if math.isfinite(rot) else "?"


def _frame_tick_labels(frames: list[dict]) -> list[str]:
    out = []
    for i, f in enumerate(frames):
        rot = _num(f.get("rotation_deg"))
        out.append(f"{i + 1}\n{_rot_label(rot)}" if math.isfinite(rot) else f"{i + 1}")
    return out


def _is_dropped(frame: dict) -> bool:
    return not str(frame.get("status", "ok")).startswith("ok")


def _fig_stars_per_frame(frames: list[dict]) -> ReportFigure | None:
    if not frames:
        return None
    n = len(frames)
    idx = np.arange(n)
    det = np.array([_num(f.get("stars_detected"), 0) for f in frames])
    ide = np.array([_num(f.get("stars_identified"), 0) for f in frames])
    fil = np.array([_num(f.get("stars_filled"), 0) for f in frames])
    rms = np.array([_num(f.get("rms_arcsec")) for f in frames])
    dropped = np.array([_is_dropped(f) for f in frames])

    fig = _figure(max(7.0, 0.45 * n + 2.0), 5.4)
    ax, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2.2, 1.0]})
    w = 0.27
    ax.bar(idx - w, det, w, color="#8c959f", label="detected")
    ax.bar(idx, ide, w, color="#1a7f37", label="identified")
    ax.bar(idx + w, fil, w, color="#d9480f", label="filled")
    top = max(1.0, float(np.nanmax(det)) if det.size else 1.0)
    for i in np.flatnonzero(dropped):
        for a in (ax, ax2):
            a.axvspan(i - 0.5, i + 0.5, color="#ffebe9", zorder=0)
        ax.text(i, top * 1.02, "dropped", ha="center", va="bottom", fontsize=7, color="#cf222e", rotation=90)
    ax.set_ylim(0, top * 1.25)
    ax.set_ylabel("stars")
    ax.legend(fontsize=8, ncol=3, loc="upper right")
    ax.grid(True, axis="y", color="#eaeef2", lw=0.6)
    ax.set_title("Stars per frame", fontsize=10)
    ok = np.isfinite(rms)
    ax2.plot(idx[ok], rms[ok], "o-", color="#1f6feb", ms=4)
    ax2.set_ylabel("plate rms [″]")
    ax2.set_ylim(0, max(0.05, float(np.nanmax(rms)) * 1.3) if ok.any() else 1.0)
    ax2.grid(True, color="#eaeef2", lw=0.6)
    ax2.set_xticks(idx)
    ax2.set_xticklabels(_frame_tick_labels(frames), fontsize=7)
    ax2.set_xlabel("frame (number, rotation)")
    ax2.set_xlim(-0.6, n - 0.4)
    fig.tight_layout()
    caption = ("Top: stars detected in each frame, identified with the catalogue, and filled from the two "
               "neighbouring frames (paper 001). Bottom: the rms of the plate-solution residuals. Clouds "
               "show as a drop of detected and identified stars; dropped frames are shaded.")
    return _make("stars_per_frame", "Stars per frame", caption, fig)


def _grid(n: int) -> tuple[int, int]:
    ncols = 4 if n > 4 else max(1, n)
    return int(math.ceil(n / ncols)), ncols


def _scatter_kinds(ax, s: dict[str, np.ndarray], kinds: Iterable[str], size_scale: float = 1.0) -> None:
    # Line2D markers (Agg's draw_markers stamps one cached marker) are much faster than scatter
    for kind in kinds:
        m = s["kind"] == kind
        if not m.any():
            continue
        label, marker, face, edge, size = _KIND_STYLE[kind]
        ms = math.sqrt(size * size_scale)
        ax.plot(s["x"][m], s["y"][m], ls="none", marker=marker, ms=ms, mfc=face if marker != "x" else edge,
                mec=edge, mew=0.7 if marker == "x" else 0.9, label=label)


def _nice_ticks(extent: float) -> list[float]:
    """0, a round step, … up to ``extent`` (3–5 ticks)."""
    step = _round_key(extent / 3.0)
    return [float(v) for v in np.arange(0.0, extent + 0.5 * step, step) if v <= extent]


def _fig_star_fields(result: dict, frames: list[dict]) -> ReportFigure | None:
    have = [f for f in frames if _stars(f)["x"].size]
    if not have:
        return None
    w, h = _sensor_extent(result, frames)
    nrows, ncols = _grid(len(frames))
    fig_w, fig_h = 2.5 * ncols + 0.7, 2.75 * nrows + 0.8
    fig = _figure(fig_w, fig_h)
    # shared axes and a fixed layout: far cheaper to draw than 16 independent, tight-laid-out axes
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False, sharex=True, sharey=True)).ravel()
    fig.subplots_adjust(left=0.7 / fig_w, right=1 - 0.1 / fig_w, bottom=0.65 / fig_h, top=1 - 0.75 / fig_h,
                        wspace=0.08, hspace=0.42)
    for ax, (i, f) in zip(axes, enumerate(frames)):
        s = _stars(f)
        _scatter_kinds(ax, s, ("unidentified", "identified", "filled"), size_scale=0.6)
        ax.set_xlim(0, w)
        ax.set_ylim(0, h)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=6)
        rot = _num(f.get("rotation_deg"))
        ide, det = f.get("stars_identified", "?"), f.get("stars_detected", "?")
        title = f"{i + 1}: {_short(f.get('file', ''))}  {_rot_label(rot)}\n{ide} of {det} identified"
        fil = int(_num(f.get("stars_filled"), 0))
        if fil:
            title += f", {fil} filled"
        # y given: matplotlib then skips its (slow) automatic title placement
        ax.set_title(title, fontsize=7, color="#cf222e" if _is_dropped(f) else "black", y=1.0, pad=3)
        if _is_dropped(f):
            ax.text(0.5, 0.5, str(f.get("status")), transform=ax.transAxes, ha="center", va="center",
                    fontsize=7, color="#cf222e", wrap=True,
                    bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "#cf222e"})
    from matplotlib.ticker import FixedLocator

    # few fixed ticks (shared axes: set once): tick creation dominates the drawing time otherwise
    axes[0].xaxis.set_major_locator(FixedLocator(_nice_ticks(w)))
    axes[0].yaxis.set_major_locator(FixedLocator(_nice_ticks(h)))
    for ax in axes[len(frames):]:
        ax.set_visible(False)
    handles = [
        axes[0].scatter([], [], marker=_KIND_STYLE[k][1], s=30,
                        **({"c": _KIND_STYLE[k][3]} if _KIND_STYLE[k][1] == "x"
                           else {"facecolors": "none", "edgecolors": _KIND_STYLE[k][3]}),
                        label=_KIND_STYLE[k][0])
        for k in ("identified", "unidentified", "filled")
    ]
    fig.legend(handles=handles, loc="upper center", ncol=3, fontsize=8, frameon=False)
    fig.supxlabel("x = column [px] (origin 0)", fontsize=8, y=0.1 / fig_h, va="bottom")
    fig.supylabel("y = row [px] (origin 0)", fontsize=8, x=0.05 / fig_w, ha="left")
    caption = ("The stars of every frame on the sensor (x = column, y = row, origin 0 at the centre of "
               "the first pixel; row 0 at the bottom as in ds9). Green circles: identified with the "
               "catalogue; grey crosses: detected but not identified; orange squares: filled from the "
               "neighbouring frames. The field turns by 45° from frame to frame with the instrument.")
    return _make("star_fields", "Star field of each frame", caption, fig)


def _round_key(v: float) -> float:
    """A round number (1, 2 or 5 × 10^k) near ``v`` for an arrow key."""
    v = max(float(v), 1e-9)
    k = 10 ** math.floor(math.log10(v))
    for m in (1, 2, 5, 10):
        if v <= m * k * 1.5:
            return m * k
    return 10 * k


def _cell_means(x, y, rx, ry, w, h, n: int = 8, min_count: int = 3):
    """Mean residual vector in an n × n grid of cells over the sensor (cells with ≥ min_count stars).

    Returns the cell centres (px), the mean components and the star count of each such cell.
    """
    ix = np.clip((x / w * n).astype(int), 0, n - 1)
    iy = np.clip((y / h * n).astype(int), 0, n - 1)
    cell = iy * n + ix
    cnt = np.bincount(cell, minlength=n * n)
    mx = np.bincount(cell, weights=rx, minlength=n * n)
    my = np.bincount(cell, weights=ry, minlength=n * n)
    ok = cnt >= min_count
    cx = (np.arange(n * n) % n + 0.5) * w / n
    cy = (np.arange(n * n) // n + 0.5) * h / n
    return cx[ok], cy[ok], mx[ok] / cnt[ok], my[ok] / cnt[ok], cnt[ok]


def _sky_to_sensor_arcsec(east_arcsec, north_arcsec, plate_rotation_deg: float, parity: int):
    """Turn sky residual components (east, north) into the frame's sensor axes (x, y).

    ``plate_rotation_deg`` and ``parity`` are the frame's plate orientation (docs/result.md,
    ``frames[].plate``; conventions of :mod:`dzc.plate`): a step of +1 px along y points at
    position angle θ (north through east), so +y = (sin θ, cos θ) in (east, north); +x is 90°
    clockwise of +y for parity +1 (east is to the left of north, as seen looking up) and 90°
    anticlockwise for parity −1, i.e. +x = (−p·cos θ, p·sin θ).  The result is the residual
    along sensor x and y, still in arcsec (same length, the plate's shear ignored)::

        x = p·(−cos θ·east + sin θ·north),   y = sin θ·east + cos θ·north
    """
    th = math.radians(float(plate_rotation_deg))
    c, s = math.cos(th), math.sin(th)
    e = np.asarray(east_arcsec, dtype=float)
    n = np.asarray(north_arcsec, dtype=float)
    p = 1.0 if parity >= 0 else -1.0
    return p * (-c * e + s * n), s * e + c * n


def _plate_orientation(frame: dict) -> tuple[float, int] | None:
    """(plate rotation [deg], parity ±1) of a frame's plate solution, None when not recorded."""
    plate = frame.get("plate") or {}
    rot = _num(plate.get("rotation_deg"))
    par = _num(plate.get("parity"))
    if not math.isfinite(rot) or par not in (1.0, -1.0):
        return None
    return rot, int(par)


@dataclass
class _ResidualData:
    """The plate residuals of the identified stars of all frames, as the residual figure draws them.

    ``east_arcsec``/``north_arcsec``: as stored (sky, plate model − catalogue);
    ``sensor_x_arcsec``/``sensor_y_arcsec``: the same vectors turned into each frame's sensor axes
    (NaN for frames without a recorded plate orientation); ``outlier``: beyond 5 robust σ;
    ``cells``: the sensor-axis mean per cell of an 8 × 8 grid (outliers left out), as
    ``(centre x [px], centre y [px], mean x [″], mean y [″], stars)``.
    """

    x_px: np.ndarray
    y_px: np.ndarray
    east_arcsec: np.ndarray
    north_arcsec: np.ndarray
    sensor_x_arcsec: np.ndarray
    sensor_y_arcsec: np.ndarray
    outlier: np.ndarray
    robust_sigma_arcsec: float
    width_px: float
    height_px: float
    n_frames: int
    n_frames_turned: int
    n_frames_unturned: int
    cells: tuple


def _residual_data(result: dict, frames: list[dict]) -> _ResidualData | None:
    """Collect the identified stars' residuals of all frames, turned into sensor axes (None: none)."""
    cols: dict[str, list] = {k: [] for k in ("x", "y", "e", "n", "sx", "sy")}
    turned = unturned = 0
    for f in frames:
        s = _stars(f)
        m = np.isfinite(s["east_arcsec"]) & np.isfinite(s["north_arcsec"]) & (s["kind"] == "identified")
        if not m.any():
            continue
        e, n = s["east_arcsec"][m], s["north_arcsec"][m]
        orient = _plate_orientation(f)
        if orient is None:
            sx = sy = np.full(e.size, np.nan)
            unturned += 1
        else:
            sx, sy = _sky_to_sensor_arcsec(e, n, *orient)
            turned += 1
        for k, v in zip(("x", "y", "e", "n", "sx", "sy"), (s["x"][m], s["y"][m], e, n, sx, sy)):
            cols[k].append(v)
    if not cols["x"]:
        return None
    x, y, e, n, sx, sy = (np.concatenate(cols[k]) for k in ("x", "y", "e", "n", "sx", "sy"))
    w, h = _sensor_extent(result, frames)
    comp = np.r_[e, n]
    rsig = max(1.4826 * float(np.median(np.abs(comp - np.median(comp)))), 1e-6)
    outlier = np.hypot(e, n) > 5 * rsig * math.sqrt(2)
    keep = ~outlier & np.isfinite(sx)
    cells = _cell_means(x[keep], y[keep], sx[keep], sy[keep], w, h)
    return _ResidualData(x, y, e, n, sx, sy, outlier, rsig, w, h, len(frames), turned, unturned, cells)


def _draw_residual_arrows(ax, d: _ResidualData) -> None:
    """Panel (a): every star's residual in sensor axes; the key (≈ the robust σ) spans 2.5 % of
    the sensor width; stars beyond 5 robust σ in red, shortened to 5σ."""
    ok = np.isfinite(d.sensor_x_arcsec)
    if not ok.any():
        ax.text(0.5, 0.5, "no plate rotation/parity in the result:\ncannot turn the residuals into sensor axes",
                transform=ax.transAxes, ha="center", va="center", fontsize=8, color="#57606a")
        return
    sx, sy, x, y = d.sensor_x_arcsec, d.sensor_y_arcsec, d.x_px, d.y_px
    rs2 = d.robust_sigma_arcsec * math.sqrt(2)
    key = _round_key(rs2)
    scale = key / (0.025 * d.width_px)
    normal, big = ok & ~d.outlier, ok & d.outlier
    q = ax.quiver(x[normal], y[normal], sx[normal], sy[normal], angles="xy", scale_units="xy", scale=scale,
                  color="#1f6feb", width=0.003, alpha=0.7)
    if big.any():
        clip = 5 * rs2 / np.maximum(np.hypot(sx[big], sy[big]), 1e-12)
        ax.quiver(x[big], y[big], sx[big] * clip, sy[big] * clip, angles="xy", scale_units="xy", scale=scale,
                  color="#cf222e", width=0.004)
    ax.quiverkey(q, 0.72, 0.955, key, f"{key:g}″", labelpos="E", coordinates="axes", fontproperties={"size": 8})


def _draw_residual_cells(ax, d: _ResidualData) -> float:
    """Panel (b): the sensor-axis mean residual per cell on its own (larger) scale; returns the
    star-weighted rms of the cell means [arcsec]."""
    cx, cy, mx, my, cnt = d.cells
    mag = np.hypot(mx, my)
    keym = _round_key(max(float(np.max(mag)) if mag.size else 0.0, d.robust_sigma_arcsec / 10))
    if cx.size:
        qm = ax.quiver(cx, cy, mx, my, angles="xy", scale_units="xy", scale=keym / (0.09 * d.width_px),
                       color="#d9480f", width=0.006)
        ax.quiverkey(qm, 0.72, 0.955, keym, f"{keym:g}″", labelpos="E", coordinates="axes",
                     fontproperties={"size": 8})
    else:
        ax.text(0.5, 0.5, "too few stars per cell", transform=ax.transAxes, ha="center", color="#57606a")
    return float(np.sqrt(np.average(mx**2 + my**2, weights=cnt))) if cnt.size else math.nan


def _draw_residual_histograms(ax, d: _ResidualData) -> None:
    """Panel (c): histograms of the sky components (east, north) as stored."""
    e, n = d.east_arcsec, d.north_arcsec
    lim = min(max(float(np.percentile(np.abs(np.r_[e, n]), 99.5)), 1e-6) * 1.1, 8 * d.robust_sigma_arcsec)
    bins = np.linspace(-lim, lim, 41)
    ax.hist(np.clip(e, -lim, lim), bins=bins, histtype="step", lw=1.5, color="#1f6feb",
            label=f"east (rms {np.sqrt(np.mean(e**2)):.3f}″)")
    ax.hist(np.clip(n, -lim, lim), bins=bins, histtype="step", lw=1.5, color="#d9480f",
            label=f"north (rms {np.sqrt(np.mean(n**2)):.3f}″)")
    ax.set_xlabel("sky residual (plate model − catalogue) [arcsec]", fontsize=8)
    ax.set_ylabel("stars", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7.5)
    ax.grid(True, color="#eaeef2", lw=0.6)
    ax.set_title("sky components east / north (the outermost\nbins hold all beyond the axis limits)", fontsize=8.5)


def _residuals_figure(d: _ResidualData):
    """The matplotlib figure of the residual section (three panels)."""
    fig = _figure(12.5, 4.6)
    ax, axm, ax2 = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.0, 1.0, 0.95]})
    _draw_residual_arrows(ax, d)
    rms = float(np.sqrt(np.mean(d.east_arcsec**2 + d.north_arcsec**2)))
    n_big = int(d.outlier.sum())
    out_txt = f"; {n_big} beyond 5σ in red, shortened" if n_big else ""
    left_out = f"; {d.n_frames_unturned} frame(s) without plate orientation left out" if d.n_frames_unturned else ""
    ax.set_title(f"each identified star, in sensor axes: {d.x_px.size} stars of {d.n_frames} frames\n"
                 f"rms {rms:.3f}″, robust σ {d.robust_sigma_arcsec:.3f}″ per axis{out_txt}{left_out}", fontsize=8.5)
    sysrms = _draw_residual_cells(axm, d)
    axm.set_title("mean per cell (8 × 8) in sensor axes: the systematic\n"
                  f"part fixed to the sensor (rms of the cell means {sysrms:.3f}″)", fontsize=9)
    for a in (ax, axm):
        a.set_xlim(0, d.width_px)
        a.set_ylim(0, d.height_px * 1.1)  # a band above the sensor for the arrow key
        a.axhline(d.height_px, color="#8c959f", lw=0.6)
        a.set_aspect("equal")
        a.tick_params(labelsize=7)
        a.set_xlabel("sensor x = column [px]; arrows: residual along sensor x", fontsize=7.5)
        a.set_ylabel("sensor y = row [px]; arrows: along sensor y", fontsize=7.5)
    _draw_residual_histograms(ax2, d)
    fig.tight_layout()
    return fig


_RESIDUALS_CAPTION = (
    "Plate-solution residuals of the identified stars of all frames, plate model − catalogue: the sky "
    "position the plate model gives the measured pixel minus the catalogue position (as stored in "
    "result.json, along east and north). In the two left panels each "
    "frame's residuals are turned from the sky into that frame's sensor axes with its plate rotation "
    "and parity (the sky turns by 45° from frame to frame, the sensor does not), and drawn as arrows at "
    "the stars' sensor positions, greatly magnified (the keys give the scale): an arrow along +x points "
    "to increasing column, along +y to increasing row (row 0 at the bottom). Left: every star — "
    "random directions are centroid noise; red arrows are stars more than 5σ off (mostly rejected by "
    "the plate fit as outliers). Middle: the mean arrow in each cell of an 8 × 8 grid (without the red "
    "outliers), on a larger scale — a pattern here (a swirl, a radial trend) is a distortion fixed to "
    "the sensor that the plate model misses. Right: the distribution of the sky components east and "
    "north.")


def _fig_residuals(result: dict, frames: list[dict]) -> ReportFigure | None:
    d = _residual_data(result, frames)
    if d is None:
        return None
    return _make("residuals", "Residual vectors", _RESIDUALS_CAPTION, _residuals_figure(d))


def _utc_seconds(text: Any) -> float:
    """POSIX seconds of an ISO 8601 UTC time stamp (``2026-03-01T14:10:05.000``, a trailing ``Z``
    allowed; a time without zone is UTC); NaN when it cannot be read."""
    from datetime import datetime, timezone

    try:
        dt = datetime.fromisoformat(str(text).strip().replace("Z", "+00:00"))
    except (TypeError, ValueError):
        return math.nan
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()


def _frame_times_s(frames: list[dict]) -> np.ndarray:
    """Mid-exposure times (``t_mid_utc``) of the frames as POSIX seconds (NaN when unreadable)."""
    return np.array([_utc_seconds(f.get("t_mid_utc")) for f in frames], dtype=float)


def _parse_times_min(frames: list[dict]) -> np.ndarray:
    """Frame mid-exposure times in minutes since the first frame (NaN when unreadable)."""
    arr = _frame_times_s(frames)
    if np.isfinite(arr).any():
        arr = (arr - np.nanmin(arr)) / 60.0
    return arr


@dataclass
class _PairSeries:
    """The pair solutions against time: minutes since the first frame (or the first pair),
    offsets from the session mean and the pairs' formal σ (NaN when absent), in arcsec."""

    t_min: np.ndarray
    north_arcsec: np.ndarray
    east_arcsec: np.ndarray
    sigma_north_arcsec: np.ndarray
    sigma_east_arcsec: np.ndarray
    used: np.ndarray
    since_first_frame: bool


def _pair_series(result: dict) -> _PairSeries | None:
    """The pairs with a solution and a readable ``epoch_utc``; None when there are none (results
    of older dzc versions carry no pair epochs)."""
    lat0 = float(result["astronomical_latitude_deg"])
    lon0 = float(result["astronomical_longitude_deg"])
    rows = []
    for p in _pairs(result):
        t = _utc_seconds(p.get("epoch_utc")) if p.get("epoch_utc") else math.nan
        e, n = _pair_offset_arcsec(p, lat0, lon0)
        if not (math.isfinite(t) and math.isfinite(e) and math.isfinite(n)):
            continue
        rows.append((t, n, e, _num(p.get("formal_sigma_latitude_arcsec")),
                     _num(p.get("formal_sigma_longitude_arcsec")), bool(p.get("used", True))))
    if not rows:
        return None
    t, n, e, sn, se, used = (np.array(c) for c in zip(*rows))
    ft = _frame_times_s(_frames(result))
    since_frame = bool(np.isfinite(ft).any())
    t0 = float(np.nanmin(ft)) if since_frame else float(t.min())
    return _PairSeries((t - t0) / 60.0, n.astype(float), e.astype(float), sn.astype(float), se.astype(float),
                       used.astype(bool), since_frame)


def _draw_pair_series_axis(ax, t, v, err, used, sigma_mean, sigma_pair, colour: str) -> None:
    """One panel of the pairs-against-time figure: points with error bars, the ±σ band of the mean
    and, dashed, ±σ of one pair."""
    if math.isfinite(sigma_mean) and sigma_mean > 0:
        ax.axhspan(-sigma_mean, sigma_mean, color="#1a7f37", alpha=0.15, lw=0,
                   label=f"±σ of the mean ({sigma_mean:.3f}″)")
    if math.isfinite(sigma_pair) and sigma_pair > 0:
        for sgn in (-1, 1):
            ax.axhline(sgn * sigma_pair, color="#57606a", ls="--", lw=0.8,
                       label=f"±σ of one pair ({sigma_pair:.3f}″)" if sgn > 0 else None)
    ax.axhline(0.0, color="#1a7f37", lw=1.0)
    yerr = np.where(np.isfinite(err), err, 0.0)
    if used.any():
        ax.errorbar(t[used], v[used], yerr=yerr[used], fmt="o", ms=4, color=colour, ecolor=colour, elinewidth=1,
                    capsize=2, label="pair (error bar: its formal σ)" if np.isfinite(err).any() else "pair")
    if (~used).any():
        ax.errorbar(t[~used], v[~used], yerr=yerr[~used], fmt="x", ms=6, color="#cf222e", ecolor="#cf222e",
                    elinewidth=1, capsize=2, label="pair rejected")
    ax.grid(True, color="#eaeef2", lw=0.6)
    ax.tick_params(labelsize=7)


def _fig_pairs_time(result: dict) -> ReportFigure | None:
    s = _pair_series(result)
    if s is None:
        return None
    u = result.get("uncertainty") if isinstance(result.get("uncertainty"), dict) else {}
    fig = _figure(8.0, 5.2)
    ax_n, ax_e = fig.subplots(2, 1, sharex=True)
    _draw_pair_series_axis(ax_n, s.t_min, s.north_arcsec, s.sigma_north_arcsec, s.used,
                           _num(result.get("sigma_latitude_arcsec")), _num(u.get("pair_sigma_latitude_arcsec")),
                           "#1f6feb")
    _draw_pair_series_axis(ax_e, s.t_min, s.east_arcsec, s.sigma_east_arcsec, s.used,
                           _num(result.get("sigma_longitude_arcsec")), _num(u.get("pair_sigma_longitude_arcsec")),
                           "#d9480f")
    ax_n.set_ylabel("latitude: Φᵢ − Φ [″]", fontsize=8)
    ax_e.set_ylabel("longitude: (Λᵢ − Λ)·cos Φ [″]", fontsize=8)
    ax_e.set_xlabel("pair epoch (mean of its two frames), minutes since the "
                    + ("first frame" if s.since_first_frame else "first pair"), fontsize=8)
    ax_n.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=4, frameon=False)
    fig.suptitle("Opposite-pair solutions over the session, relative to the session mean", fontsize=10)
    fig.tight_layout()
    caption = ("Each pair's latitude (top) and longitude as east–west arc (bottom) minus the session mean, "
               "in arcseconds, at the pair's epoch (pairs[].epoch_utc, the mean of its two frames' epochs). "
               "Error bars: the pair's formal σ; shaded band: ±1σ of the session mean (the summary's σ); "
               "dashed: ±1σ of one pair. A trend over the session (refraction, a drifting levelling, "
               "timing) shows here where the scatter plot of the pairs hides it.")
    return _make("pairs_time", "Per-pair solutions over time", caption, fig)


def _model_rows(result: dict, s_lat, s_lon) -> list[tuple[str, str, str, str]]:
    """The gravity-field model's deflection beside the measured one, and measured − model."""
    mx, me = _num(result.get("model_xi_arcsec")), _num(result.get("model_eta_arcsec"))
    name = result.get("model_name")
    if mx is None or me is None:
        return [("Gravity-field model", "—", "", "not available: pip install 'dzc[geoid]' (docs/geoid.md)"
                 if "model_xi_arcsec" in result else "")]
    rows = [(f"Model ξ, η ({name})", f"{mx:+.3f}″, {me:+.3f}″", "", "")]
    xi, eta = _num(result.get("xi_arcsec")), _num(result.get("eta_arcsec"))
    if xi is not None and eta is not None:
        rows.append(("Measured − model ξ, η", f"{xi - mx:+.3f}″, {eta - me:+.3f}″", "",
                     f"± {_fmt(s_lat)}″, ± {_fmt(s_lon)}″ (measurement only)"))
    return rows


def _fig_cycles(result: dict) -> ReportFigure | None:
    """The per-cycle solutions of a long occupation against time, with the trend line
    (result ``cycles`` and ``time_series``, docs/method.md "Long occupations")."""
    from astropy.time import Time

    cyc = [c for c in (result.get("cycles") or []) if isinstance(c, dict) and c.get("epoch_utc")]
    if len(cyc) < 2:
        return None
    t = Time([c["epoch_utc"] for c in cyc], scale="utc").jd
    t_h = (t - t[0]) * 24.0
    lat0, lon0 = _num(result.get("astronomical_latitude_deg")), _num(result.get("astronomical_longitude_deg"))
    if lat0 is None or lon0 is None:
        return None
    y_n = np.array([(c["astronomical_latitude_deg"] - lat0) * 3600.0 for c in cyc])
    y_e = np.array([float(east_arc_arcsec(c["astronomical_longitude_deg"], lon0, lat0)) for c in cyc])
    ts = result.get("time_series") if isinstance(result.get("time_series"), dict) else {}
    fig = _figure(8.0, 5.0)
    axes = fig.subplots(2, 1, sharex=True)
    for ax, y, key, axis, col in ((axes[0], y_n, "sigma_latitude_arcsec", "latitude", "#1f6feb"),
                                  (axes[1], y_e, "sigma_longitude_arcsec", "longitude", "#d9480f")):
        ax.errorbar(t_h, y, yerr=[_num(c.get(key)) or 0.0 for c in cyc], fmt="o", color=col, ms=4, capsize=2)
        ax.axhline(0.0, color="0.5", lw=0.8)
        slope = _num(ts.get(f"trend_{axis}_arcsec_per_hour"))
        if slope is not None:
            tc = t_h - t_h.mean()
            ax.plot(t_h, y.mean() + slope * tc, "--", color="0.2", lw=1,
                    label=f"trend {slope:+.3f}″/h ± {_num(ts.get(f'sigma_trend_{axis}_arcsec_per_hour')) or 0:.3f}"
                    + (" (detected)" if ts.get(f"trend_detected_{axis}") else ""))
            ax.legend(fontsize=7, frameon=False)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("Φ_cycle − Φ [″]", fontsize=8)
    axes[1].set_ylabel("(Λ_cycle − Λ)·cos Φ [″]", fontsize=8)
    axes[1].set_xlabel("hours since the first cycle", fontsize=8)
    fig.suptitle("Per-cycle solutions over the occupation", fontsize=10)
    fig.tight_layout()
    caption = ("Each cycle of 8 pairs solved on its own (result cycles[]), minus the session value, with its σ. "
               "Dashed: the weighted trend (time_series); anomalous refraction drifting over hours shows as a "
               "trend, and errors shared by consecutive cycles make the session's σ larger (time_series.sigma_*).")
    return _make("cycles", "Per-cycle solutions over time", caption, fig)


def _fig_tilt(frames: list[dict]) -> ReportFigure | None:
    tx = np.array([_num(f.get("tilt_x_arcsec")) for f in frames])
    ty = np.array([_num(f.get("tilt_y_arcsec")) for f in frames])
    if not (np.isfinite(tx).any() or np.isfinite(ty).any()):
        return None
    t = _parse_times_min(frames)
    use_time = np.isfinite(t).sum() >= 2
    xaxis = t if use_time else np.arange(len(frames), dtype=float) + 1
    fig = _figure(8.0, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    for v, lab, col in ((tx, "TILTX (along image x)", "#1f6feb"), (ty, "TILTY (along image y)", "#d9480f")):
        m = np.isfinite(v) & np.isfinite(xaxis)
        ax.plot(xaxis[m], v[m], "o-", ms=4, color=col, label=lab)
    for i, f in enumerate(frames):
        rot = _num(f.get("rotation_deg"))
        if math.isfinite(rot) and math.isfinite(xaxis[i]):
            ax.annotate(_rot_label(rot), (xaxis[i], 1), xytext=(0, -3), textcoords="offset points",
                        xycoords=("data", "axes fraction"), ha="center", va="top", fontsize=6, color="#57606a")
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi + 0.12 * (hi - lo))  # room for the rotation labels at the top
    ax.set_xlabel("minutes since the first frame (labels at the top: rotation)" if use_time
                  else "frame (labels at the top: rotation)")
    ax.set_ylabel("tilt reading [arcsec]")
    ax.grid(True, color="#eaeef2", lw=0.6)
    ax.legend(fontsize=8)
    ax.set_title("Tilt-meter readings (frame header TILTX, TILTY)", fontsize=10)
    fig.tight_layout()
    caption = ("The tilt-meter readings stored with each frame. A reading that turns with the instrument "
               "(a sine over one revolution) is the tilt meter's zero offset; it cancels in each opposite "
               "pair. A drift over the session is a change of the instrument's levelling, which the tilt "
               "correction removes from each pair's solution.")
    return _make("tilt", "Tilt readings over the session", caption, fig)


def _fig_defects(result: dict, frames: list[dict]) -> ReportFigure | None:
    """The sensor's defect map (result["defects"]) and each frame's masked trails."""
    d = result.get("defects") or {}
    xy = np.asarray(d.get("pixels_xy") or [], float).reshape(-1, 2)
    cols = [c.get("x") for c in d.get("columns") or []]
    rows = [r.get("y") for r in d.get("rows") or []]
    lines = [(f.get("file", ""), ln) for f in frames for ln in ((f.get("extraction") or {}).get("masked_lines") or [])]
    if not (len(xy) or cols or rows or lines):
        return None
    w, h = _sensor_extent(result, frames)
    fig = _figure(6.4, 6.4 * h / w + 0.6 if w > 0 else 6.4)
    ax = fig.add_subplot(1, 1, 1)
    if len(xy):
        ax.plot(xy[:, 0], xy[:, 1], "s", ms=1.6, color="#cf222e", label=f"defect pixels ({int(d.get('n_pixels', len(xy)))})")
    for k, c in enumerate(cols):
        ax.axvline(c, color="#8250df", lw=0.9, label="offset columns" if k == 0 else None)
    for k, r in enumerate(rows):
        ax.axhline(r, color="#bf8700", lw=0.9, label="offset rows" if k == 0 else None)
    seen = False
    for name, ln in lines:
        x0, y0, dx, dy = (_num(ln.get(k)) for k in ("x_px", "y_px", "dx", "dy"))
        if not all(math.isfinite(v) for v in (x0, y0, dx, dy)):
            continue
        t = np.array([-2.0, 2.0]) * (w + h)
        ax.plot(x0 + t * dx, y0 + t * dy, "-", color="#1f6feb", lw=0.8, alpha=0.7,
                label=None if seen else "masked trails / lines (per frame)")
        seen = True
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(-0.5, h - 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x = column [px] (origin 0)")
    ax.set_ylabel("y = row [px] (origin 0)")
    ax.legend(fontsize=7, loc="upper right", framealpha=0.85)
    src = d.get("source", "none")
    ax.set_title(f"Defect map (source: {src}, {d.get('frames_used', 0)} frames)", fontsize=10)
    fig.tight_layout()
    caption = ("Pixels that are outliers at the same sensor position in most frames (hot, warm or dead "
               "pixels), columns and rows with an offset level, all fixed to the sensor while the sky "
               "turns across it: they are masked (pixels) or levelled (columns, rows) before the stars "
               "are extracted. Blue lines: straight trails (satellites, aircraft) and other lines found "
               "in single frames; their band is masked in that frame only.")
    return _make("defects", "Sensor defects", caption, fig)


def _fig_filled(result: dict, frames: list[dict]) -> ReportFigure | None:
    fill_frames = [(i, f) for i, f in enumerate(frames)
                   if int(_num(f.get("stars_filled"), 0)) > 0 or (_stars(f)["kind"] == "filled").any()]
    if not fill_frames:
        return None
    w, h = _sensor_extent(result, frames)
    n = len(fill_frames)
    ncols = min(3, n)
    nrows = int(math.ceil(n / ncols))
    fig = _figure(3.9 * ncols + 0.3, 3.9 * nrows + 0.5)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    for ax, (i, f) in zip(axes, fill_frames):
        s = _stars(f)
        m = s["kind"] == "identified"
        ax.plot(s["x"][m], s["y"][m], ls="none", marker="o", ms=3.7, color="#1f6feb", label="identified in the frame")
        m = s["kind"] == "filled"
        ax.plot(s["x"][m], s["y"][m], ls="none", marker="x", ms=5.5, mew=1.2, color="#cf222e", label="filled point")
        ax.set_xlim(0, w)
        ax.set_ylim(0, h)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
        ax.set_title(f"frame {i + 1}: {_short(f.get('file', ''))}  ({int(m.sum())} filled, "
                     f"{int((s['kind'] == 'identified').sum())} identified)", fontsize=8)
        ax.set_xlabel("x [px]", fontsize=7)
        ax.set_ylabel("y [px]", fontsize=7)
    for ax in axes[n:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    caption = ("Frames that had missing stars (clouds) and were filled from their two neighbours with the "
               "star-trajectory model of paper 001 (x′ = a·x − b·y + c₁, y′ = b·x + a·y + c₂, eqs. 7–9): "
               "blue dots are the stars identified in the frame itself, red crosses the filled points "
               "(paper 001, fig. 7).")
    return _make("filled", "Filled points of cloudy frames", caption, fig)


def _study_rows(study: Any) -> list[dict]:
    """Normalise an approximate-position study (``dzc study approx-position --json``) to rows.

    The study's ``rows`` each have ``axis`` ("lat" or "lon"), ``offset_lat_deg``,
    ``offset_lon_deg``, ``stars_identified`` and ``identified_ok``.  Also accepted: a bare list
    of such rows, or columnar ``{"offset_deg": [...], "stars_identified": [...]}``.  Rows
    without ``axis`` are put on the axis whose offset is non-zero.
    """
    if study is None:
        return []
    if isinstance(study, dict):
        if isinstance(study.get("rows"), list):
            study = study["rows"]
        else:
            cols = {k: v for k, v in study.items() if isinstance(v, list)}
            n = max((len(v) for v in cols.values()), default=0)
            study = [{k: (v[i] if i < len(v) else None) for k, v in cols.items()} for i in range(n)]
    if not isinstance(study, list):
        return []
    rows = []
    for r in study:
        if not isinstance(r, dict):
            continue
        nid = _num(r.get("stars_identified"))
        if not math.isfinite(nid):
            continue
        dlat, dlon = _num(r.get("offset_lat_deg"), 0.0), _num(r.get("offset_lon_deg"), 0.0)
        axis = r.get("axis")
        if axis not in ("lat", "lon"):
            if "offset_deg" in r:
                axis, off = "any", _num(r.get("offset_deg"))
            else:
                axis = "lon" if dlon != 0.0 and dlat == 0.0 else "lat"
        if axis == "lat":
            off = dlat
        elif axis == "lon":
            off = dlon
        ok = r.get("identified_ok")
        rows.append({"axis": axis, "off": off, "n": nid, "ok": True if ok is None else bool(ok)})
    return rows


def _fig_study(study: Any) -> ReportFigure | None:
    rows = _study_rows(study)
    if not rows:
        return None
    fig = _figure(8.0, 4.4)
    ax = fig.add_subplot(1, 1, 1)
    styles = {"lat": ("offset in latitude", "#1f6feb"), "lon": ("offset in longitude", "#d9480f"),
              "any": ("offset of the approximate position", "#1f6feb")}
    meta = study if isinstance(study, dict) else {}
    for axis, (label, col) in styles.items():
        rr = sorted((r for r in rows if r["axis"] == axis), key=lambda r: r["off"])
        if not rr:
            continue
        off = np.array([r["off"] for r in rr])
        n = np.array([r["n"] for r in rr])
        ok = np.array([r["ok"] for r in rr])
        ax.plot(off, np.where(ok, n, 0), "-", color=col, lw=1.2)
        ax.plot(off[ok], n[ok], "o", color=col, ms=4, label=label)
        if (~ok).any():
            ax.plot(off[~ok], np.zeros((~ok).sum()), "x", color=col, ms=6, mew=1.5)
        b = _num(meta.get(f"eq15_max_{axis}_error_deg"))
        if math.isfinite(b):
            for sgn in (-1, 1):
                ax.axvline(sgn * b, color=col, ls="--", lw=0.9)
    if any(not r["ok"] for r in rows):
        ax.plot([], [], "x", color="#57606a", label="identification failed")
    ax.set_xlabel("approximate position − reference position [deg] (dashed: the bounds of eq. 15)")
    ax.set_ylabel("stars identified")
    ax.set_ylim(bottom=-0.04 * max(1.0, max(r["n"] for r in rows)))
    ax.grid(True, color="#eaeef2", lw=0.6)
    ax.legend(fontsize=8)
    frame = meta.get("frame")
    ax.set_title("Identified stars vs. the approximate position" + (f" (frame {frame})" if frame else "")
                 + " — paper 000, fig. 8", fontsize=10)
    fig.tight_layout()
    caption = ("How many stars the local star identification finds when the approximate station position "
               "(the centre of the catalogue window) is offset from the reference position, in latitude "
               "and in longitude (paper 000, §2 and fig. 8). The count falls as the offset grows; crosses "
               "mark offsets where identification failed. Dashed lines: the largest offsets for which eq. "
               "(15) guarantees that the catalogue window still overlaps the field.")
    return _make("study", "Approximate-position study", caption, fig)


def build_figures(result: dict, *, study: Any = None) -> tuple[list[ReportFigure], list[tuple[str, str]]]:
    """All figures of the report, and notes for the sections that have nothing to plot."""
    frames = _frames(result)
    notes = _Notes()
    figs: list[ReportFigure] = []
    f = _fig_pairs(result)
    figs.append(f) if f else notes.add("Per-pair solutions", "The result lists no pair solutions.")
    f = _fig_pairs_time(result)
    figs.append(f) if f else notes.add("Per-pair solutions over time", "The pairs carry no epochs "
                                       "(pairs[].epoch_utc; results of older dzc versions).")
    f = _fig_cycles(result)
    if f:
        figs.append(f)
    f = _fig_stars_per_frame(frames)
    figs.append(f) if f else notes.add("Stars per frame", "The result lists no frames.")
    f = _fig_star_fields(result, frames)
    figs.append(f) if f else notes.add("Star fields", "The result carries no star tables (frames[i].stars).")
    f = _fig_residuals(result, frames)
    figs.append(f) if f else notes.add("Residual vectors", "The result carries no residuals of identified stars.")
    f = _fig_tilt(frames)
    figs.append(f) if f else notes.add("Tilt readings", "No frame has tilt readings (TILTX/TILTY absent).")
    f = _fig_defects(result, frames)
    figs.append(f) if f else notes.add("Sensor defects", "No defect pixels, offset columns or trails were found "
                                       "(or the defect map was switched off).")
    f = _fig_filled(result, frames)
    if f:
        figs.append(f)
    else:
        fill = (result.get("settings") or {}).get("fill", None)
        notes.add("Filled points", "No frame needed filling." if fill is not False else
                  "Filling was switched off for this solution.")
    if study is None:
        study = result.get("study")
    f = _fig_study(study)
    if f:
        figs.append(f)
    else:
        notes.add("Approximate-position study", "Not run for this session: 'dzc study approx-position "
                  "SESSION --json study.json', then 'dzc report result.json --study study.json'.")
    return figs, notes.items


# ------------------------------------------------------------------------------------------
# the instrument calibration (dzc calibrate, docs/calibration.md)
# ------------------------------------------------------------------------------------------

#: the blocks of an instrument calibration, in the order of the report, with their titles
_CALIB_BLOCKS = (("tiltmeter", "Tiltmeter"), ("camera", "Camera model"), ("encoder", "Rotation encoder"),
                 ("axis_pixel", "Axis pixel"), ("reference", "Reference deflection"))

_INSTRUMENT_EXPECTED = "an instrument.json written by 'dzc calibrate'"

#: colours of the sessions in the calibration figures (matplotlib's tab10, fixed here)
_SESSION_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
                    "#7f7f7f", "#bcbd22", "#17becf")


@dataclass
class CalibrationSection:
    """The "Instrument calibration" section: the calibration, its figures and notes, and the
    sha256 of the file it was read from (None when it was given as a dictionary)."""

    instrument: dict
    figures: list[ReportFigure]
    notes: list[tuple[str, str]]
    sha256: str | None = None
    file: str | None = None


def is_instrument(obj: Any) -> bool:
    """True for a dictionary that says it is an instrument calibration (``"format": "dzc-instrument"``)."""
    return isinstance(obj, dict) and obj.get("format") == INSTRUMENT_FORMAT


def _check_instrument(obj: Any, path: str | os.PathLike | None) -> None:
    """Raise :class:`ReportError` for anything but a dzc-instrument calibration this dzc reads."""
    if not isinstance(obj, dict):
        raise ReportError("not a dzc instrument calibration (expected a JSON object, see docs/calibration.md)",
                          path=path)
    fmt = obj.get("format")
    if fmt != INSTRUMENT_FORMAT:
        what = "this is a result.json; " if "astronomical_latitude_deg" in obj else ""
        raise ReportError(f"not a dzc instrument calibration: {what}format is {fmt!r}, expected "
                          f"{INSTRUMENT_FORMAT!r} (see docs/calibration.md)", path=path)
    ver = obj.get("format_version")
    if isinstance(ver, bool) or not isinstance(ver, int) or ver < 1:
        raise ReportError(f"format_version is not a version number: {ver!r}", path=path)
    if ver > INSTRUMENT_FORMAT_VERSION:
        raise ReportError(f"format_version {ver} is newer than this dzc reads ({INSTRUMENT_FORMAT_VERSION}); "
                          "update dzc", path=path)
    for key, _ in _CALIB_BLOCKS + (("diagnostics", ""), ("instrument", "")):
        if obj.get(key) is not None and not isinstance(obj[key], dict):
            raise ReportError(f"'{key}' should be an object or null", path=path)
    for key in ("sessions", "undetermined"):
        if obj.get(key) is not None and not isinstance(obj[key], list):
            raise ReportError(f"'{key}' should be a list", path=path)


def _read_instrument(path: str | os.PathLike) -> tuple[dict, str]:
    """An instrument calibration read from a file and checked, and the sha256 of the file's bytes."""
    p = Path(path)
    obj, raw = _read_json(p, missing="no such instrument file", expected=_INSTRUMENT_EXPECTED)
    _check_instrument(obj, p)
    return obj, hashlib.sha256(raw).hexdigest()


def load_instrument(path: str | os.PathLike) -> dict:
    """Read an ``instrument.json`` (docs/calibration.md); raise :class:`ReportError` naming the
    file when it is missing, not JSON, not a dzc-instrument file or of a newer format_version."""
    return _read_instrument(path)[0]


def is_instrument_file(path: str | os.PathLike) -> bool:
    """True if ``path`` is a JSON file whose "format" is "dzc-instrument" (by content, not by
    name); False for anything else, also for a file that cannot be read."""
    try:
        obj, _ = _read_json(path, missing="", expected="")
    except ReportError:
        return False
    return is_instrument(obj)


def _block(instrument: dict, key: str) -> dict:
    b = instrument.get(key)
    return b if isinstance(b, dict) else {}


def _diagnostics(instrument: dict, key: str) -> Any:
    d = instrument.get("diagnostics")
    return d.get(key) if isinstance(d, dict) else None


def _diag_rows(instrument: dict, key: str) -> list[dict]:
    rows = _diagnostics(instrument, key)
    return [r for r in rows if isinstance(r, dict)] if isinstance(rows, list) else []


def _session_numbers(rows: list[dict]) -> np.ndarray:
    """The ``session`` of each diagnostics row as an integer (0 when absent)."""
    out = []
    for r in rows:
        v = _num(r.get("session"), 0.0)
        out.append(int(v) if math.isfinite(v) else 0)
    return np.array(out, dtype=int)


def _session_label(instrument: dict, number: int) -> str:
    for s in instrument.get("sessions") or []:
        if isinstance(s, dict) and _num(s.get("index")) == number and s.get("source"):
            src = str(s["source"]).rstrip("/\\")
            return f"{number}: {Path(src).name or src}"      # a session folder by its name
    return f"session {number}" if number else "session ?"


def _session_colour(number: int) -> str:
    return _SESSION_COLOURS[(number - 1) % len(_SESSION_COLOURS)]


def _columns(rows: list[dict], keys: Iterable[str]) -> dict[str, np.ndarray]:
    """Float columns (NaN for null or missing) of diagnostics rows."""
    return {k: np.array([_num(r.get(k)) for r in rows], dtype=float) for k in keys}


def _session_legend(fig, instrument: dict, sessions: Iterable[int], extra=()) -> None:
    """One legend for the figure: a coloured dot per session, then ``extra`` (handle, label)."""
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], ls="none", marker="o", ms=6, color=_session_colour(s)) for s in sessions]
    labels = [_session_label(instrument, s) for s in sessions]
    for h, lab in extra:
        handles.append(h)
        labels.append(lab)
    fig.legend(handles, labels, loc="upper center", ncol=min(6, max(1, len(labels))), fontsize=7.5, frameon=False)


def _rms(v: np.ndarray) -> float:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v**2))) if v.size else math.nan


def _not_drawn(instrument: dict, key: str, missing: str) -> str:
    """The note for a calibration figure without data: the block's state and what is missing."""
    b = _block(instrument, key)
    if b and b.get("determined") is False:
        return f"Not determined: {b.get('reason') or 'no reason given'}. {missing}"
    if not b:
        return f"The calibration has no {key} block. {missing}"
    return missing


# --- tiltmeter ----------------------------------------------------------------------------

def _tilt_pair_data(instrument: dict) -> tuple[dict[str, np.ndarray], np.ndarray] | None:
    """Columns of ``diagnostics.tilt_pairs`` and their sessions; None when no pair has an
    astrometric tilt with a reading or a calibrated reading on either axis."""
    rows = _diag_rows(instrument, "tilt_pairs")
    keys = [f"{q}_{a}_arcsec" for q in ("astrometric", "reading", "calibrated") for a in "xy"]
    c = _columns(rows, keys)
    if not rows:
        return None
    ok = False
    for a in "xy":
        have = np.isfinite(c[f"reading_{a}_arcsec"]) | np.isfinite(c[f"calibrated_{a}_arcsec"])
        ok |= bool((np.isfinite(c[f"astrometric_{a}_arcsec"]) & have).any())
    return (c, _session_numbers(rows)) if ok else None


def _draw_tilt_axis(ax, axr, c: dict[str, np.ndarray], sessions: np.ndarray, a: str) -> None:
    """One axis (x or y) of the tiltmeter figure: readings against the astrometric tilt (``ax``)
    and the calibrated residuals (``axr``)."""
    t = c[f"astrometric_{a}_arcsec"]
    rd, cal = c[f"reading_{a}_arcsec"], c[f"calibrated_{a}_arcsec"]
    for s in np.unique(sessions):
        m = (sessions == s) & np.isfinite(t)
        col = _session_colour(int(s))
        ax.plot(t[m], rd[m], ls="none", marker="o", ms=6, mfc="none", mec=col, mew=1.0)
        ax.plot(t[m], cal[m], ls="none", marker="o", ms=3.2, color=col)
        axr.plot(t[m], cal[m] - t[m], ls="none", marker="o", ms=4, color=col)
    vals = np.r_[t, rd, cal]
    vals = vals[np.isfinite(vals)]
    lo, hi = (float(vals.min()), float(vals.max())) if vals.size else (-1.0, 1.0)
    pad = 0.05 * max(hi - lo, 1e-3)
    ax.plot([lo - pad, hi + pad], [lo - pad, hi + pad], color="#57606a", lw=0.9, zorder=0)
    ax.set_title(f"image {a}: rms reading − astrometric {_fmt(_rms(rd - t))}″, "
                 f"calibrated − astrometric {_fmt(_rms(cal - t))}″", fontsize=8.5)
    ax.set_xlabel(f"astrometric tilt along image {a} [″]", fontsize=8)
    ax.set_ylabel("reading (open), calibrated reading (filled) [″]", fontsize=8)
    axr.axhline(0.0, color="#57606a", lw=0.9, zorder=0)
    axr.set_xlabel(f"astrometric tilt along image {a} [″]", fontsize=8)
    axr.set_ylabel(f"calibrated − astrometric, {a} [″]", fontsize=8)
    for x in (ax, axr):
        x.grid(True, color="#eaeef2", lw=0.6)
        x.tick_params(labelsize=7)


def _fig_calib_tilt(instrument: dict) -> ReportFigure | None:
    """Tiltmeter: the pairs' readings and calibrated readings against the astrometric tilt."""
    data = _tilt_pair_data(instrument)
    if data is None:
        return None
    c, sessions = data
    from matplotlib.lines import Line2D

    fig = _figure(10.0, 8.6)
    axes = fig.subplots(2, 2, gridspec_kw={"height_ratios": [1.6, 1.0]})
    for k, a in enumerate("xy"):
        _draw_tilt_axis(axes[0, k], axes[1, k], c, sessions, a)
    extra = [(Line2D([], [], ls="none", marker="o", ms=6, mfc="none", mec="#57606a"), "reading (half difference)"),
             (Line2D([], [], ls="none", marker="o", ms=3.2, color="#57606a"), "calibrated reading"),
             (Line2D([], [], color="#57606a", lw=0.9), "y = x")]
    _session_legend(fig, instrument, [int(s) for s in np.unique(sessions)], extra)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    b = _block(instrument, "tiltmeter")
    caption = ("Each opposite pair of the calibration sessions (colour: session): the tiltmeter's reading "
               "(half the difference of the two frames' readings, the zero offset cancels; open circles) "
               "and the calibrated reading (the calibration's matrix⁻¹ · reading; dots) against the "
               "astrometric tilt of the pair (its astrometric rotation axis minus the fitted plumb line), "
               "per axis of the first frame's image, in arcsec. Calibrated readings on the line y = x mean "
               "the scales (here " + f"{_fmt(b.get('scale_x'), '.4f')}, {_fmt(b.get('scale_y'), '.4f')}) and "
               f"the axes' angle ({_fmt(b.get('axes_angle_deg'), '.3f')}°) are right. Bottom: the calibrated "
               "reading minus the astrometric tilt: noise, no trend with the tilt.")
    return _make("calib_tiltmeter", "Tiltmeter against the astrometric tilt", caption, fig)


# --- camera -------------------------------------------------------------------------------

@dataclass
class _CameraField:
    """``diagnostics.camera_field``: bin centres (px) and the mean residuals per bin (NaN: no
    star), as (ny, nx) arrays; the sensor's size and the principal point when known."""

    x_px: np.ndarray
    y_px: np.ndarray
    before: tuple[np.ndarray, np.ndarray] | None
    after: tuple[np.ndarray, np.ndarray] | None
    width_px: float
    height_px: float
    principal_px: tuple[float, float] | None


def _grid_array(v: Any, ny: int, nx: int) -> np.ndarray | None:
    """A [iy][ix] list of lists (null where no star) as a float (ny, nx) array; None if it is not one."""
    if not isinstance(v, list) or len(v) != ny or not all(isinstance(r, list) and len(r) == nx for r in v):
        return None
    return np.array([[_num(e) for e in r] for r in v], dtype=float)


def _field_pair(cf: dict, which: str, ny: int, nx: int) -> tuple[np.ndarray, np.ndarray] | None:
    dx, dy = _grid_array(cf.get(f"{which}_dx_px"), ny, nx), _grid_array(cf.get(f"{which}_dy_px"), ny, nx)
    if dx is None or dy is None or not (np.isfinite(dx) & np.isfinite(dy)).any():
        return None
    return dx, dy


def _bin_edges_extent(centres: np.ndarray) -> float:
    """The sensor size implied by evenly spaced bin centres (the last bin's far edge, origin 0)."""
    step = float(np.median(np.diff(centres))) if centres.size > 1 else 2.0 * float(centres[0] + 0.5)
    return float(centres[-1] + 0.5 * step + 0.5)


def _camera_field(instrument: dict) -> _CameraField | None:
    cf = _diagnostics(instrument, "camera_field")
    if not isinstance(cf, dict):
        return None
    x = np.array([_num(v) for v in cf.get("x_px") or []], dtype=float)
    y = np.array([_num(v) for v in cf.get("y_px") or []], dtype=float)
    if not (x.size and y.size and np.isfinite(x).all() and np.isfinite(y).all()):
        return None
    before, after = _field_pair(cf, "before", y.size, x.size), _field_pair(cf, "after", y.size, x.size)
    if before is None and after is None:
        return None
    inst, cam = _block(instrument, "instrument"), _block(instrument, "camera")
    w, h = _num(inst.get("sensor_nx_px")), _num(inst.get("sensor_ny_px"))
    w = w if math.isfinite(w) and w > 0 else _bin_edges_extent(x)
    h = h if math.isfinite(h) and h > 0 else _bin_edges_extent(y)
    px, py = _num(cam.get("principal_x_px")), _num(cam.get("principal_y_px"))
    pp = (px, py) if math.isfinite(px) and math.isfinite(py) else None
    return _CameraField(x, y, before, after, w, h, pp)


def _field_rms_max(field: tuple[np.ndarray, np.ndarray] | None) -> tuple[float, float]:
    if field is None:
        return math.nan, math.nan
    mag = np.hypot(*field)
    mag = mag[np.isfinite(mag)]
    return (float(np.sqrt(np.mean(mag**2))), float(mag.max())) if mag.size else (math.nan, math.nan)


def _draw_field_panel(ax, d: _CameraField, field, scale: float, key: float, title: str) -> None:
    """One quiver panel of the camera figure: the sensor outline, an arrow per bin, the key."""
    from matplotlib.patches import Rectangle

    ax.add_patch(Rectangle((-0.5, -0.5), d.width_px, d.height_px, fill=False, ec="#57606a", lw=1.0))
    gx, gy = np.meshgrid(d.x_px, d.y_px)
    if field is None:
        ax.text(0.5, 0.5, "no residuals in the calibration", transform=ax.transAxes, ha="center",
                va="center", fontsize=8, color="#57606a")
    else:
        dx, dy = field
        ok = np.isfinite(dx) & np.isfinite(dy)
        q = ax.quiver(gx[ok], gy[ok], dx[ok], dy[ok], angles="xy", scale_units="xy", scale=scale,
                      color="#1f6feb", width=0.005)
        ax.quiverkey(q, 0.70, 0.955, key, f"{key:g} px", labelpos="E", coordinates="axes",
                     fontproperties={"size": 8})
        if (~ok).any():
            ax.plot(gx[~ok], gy[~ok], ls="none", marker="x", ms=4, color="#afb8c1", label="bin without stars")
    if d.principal_px is not None:
        ax.plot(*d.principal_px, ls="none", marker="+", ms=12, mew=1.6, color="#8250df", label="principal point")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper left", framealpha=0.85)
    ax.set_xlim(-0.5 - 0.06 * d.width_px, d.width_px - 0.5 + 0.06 * d.width_px)
    ax.set_ylim(-0.5 - 0.06 * d.height_px, d.height_px * 1.15)   # a band above the sensor for the key
    ax.set_aspect("equal")
    ax.set_xlabel("sensor x = column [px] (origin 0)", fontsize=8)
    ax.set_ylabel("sensor y = row [px] (origin 0)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title(title, fontsize=8.5)


def _fig_calib_camera(instrument: dict) -> ReportFigure | None:
    """Camera model: the residual field on the sensor before and after, two quiver panels."""
    d = _camera_field(instrument)
    if d is None:
        return None
    rb, mb = _field_rms_max(d.before)
    ra, ma = _field_rms_max(d.after)
    key_b = _round_key(np.nanmax([mb, ma]))
    # the field after on the scale of the one before, unless that would hide what is left
    key_a = key_b if not (ma < 0.25 * mb) else _round_key(ma)
    step = min(float(np.median(np.diff(d.x_px))) if d.x_px.size > 1 else d.width_px,
               float(np.median(np.diff(d.y_px))) if d.y_px.size > 1 else d.height_px)
    fig = _figure(11.0, 5.9)
    ax_b, ax_a = fig.subplots(1, 2)
    # an arrow of the key's length spans 0.8 of a bin
    _draw_field_panel(ax_b, d, d.before, key_b / (0.8 * step), key_b, "before: each frame's own plate model\n"
                      f"rms of the bins {_fmt(rb)} px, largest {_fmt(mb)} px")
    same = "same scale" if key_a == key_b else f"arrows {key_b / key_a:g}× longer than on the left"
    _draw_field_panel(ax_a, d, d.after, key_a / (0.8 * step), key_a, f"after: with the camera model ({same})\n"
                      f"rms of the bins {_fmt(ra)} px, largest {_fmt(ma)} px")
    fig.tight_layout()
    cam = _block(instrument, "camera")
    caption = ("The mean pixel residual (measured − model, in the sensor's x and y, px) of all calibration "
               "frames' stars in bins of the sensor, drawn at the bin centres (the keys give the scale; the "
               "right panel is magnified when what is left is much smaller, its title says so; +x = increasing "
               "column, +y = increasing row, row 0 at the bottom). Left: "
               "with each frame's own plate model (what the solver fits without a camera model); right: with "
               f"the camera model ({cam.get('model') or '?'}, plate model {cam.get('plate_model') or '?'}). "
               "A pattern left on the right is distortion the model misses; grey crosses are bins without "
               "stars; the cross marks the principal point.")
    return _make("calib_camera", "Camera residual field", caption, fig)


# --- encoder ------------------------------------------------------------------------------

def _model_curve(r_deg: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The encoder model as a curve over one turn through the frames' ``model_arcsec``: the
    sinusoid c + a·cos R + b·sin R fitted to them when it passes through them, else a polyline."""
    ok = np.isfinite(r_deg) & np.isfinite(m)
    r, v = r_deg[ok], m[ok]
    if r.size >= 3:
        rad = np.radians(r)
        design = np.stack([np.ones_like(rad), np.cos(rad), np.sin(rad)], axis=1)
        coef, *_ = np.linalg.lstsq(design, v, rcond=None)
        if np.max(np.abs(design @ coef - v)) <= 1e-3 * max(float(np.max(np.abs(v))), 1.0):
            rr = np.linspace(0.0, 360.0, 361)
            t = np.radians(rr)
            return rr, coef[0] + coef[1] * np.cos(t) + coef[2] * np.sin(t)
    order = np.argsort(r)
    return r[order], v[order]


def _fig_calib_encoder(instrument: dict) -> ReportFigure | None:
    """Encoder: each frame's residual against ROTATANG with the model, and what the model leaves."""
    rows = _diag_rows(instrument, "encoder_frames")
    c = _columns(rows, ("rotatang_deg", "residual_arcsec", "model_arcsec"))
    if not rows or not (np.isfinite(c["rotatang_deg"]) & np.isfinite(c["residual_arcsec"])).any():
        return None
    r = c["rotatang_deg"] % 360.0
    res, mod = c["residual_arcsec"], c["model_arcsec"]
    sessions = _session_numbers(rows)
    fig = _figure(8.6, 6.6)
    ax, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [1.5, 1.0]})
    for s in np.unique(sessions):
        m = sessions == s
        ax.plot(r[m], res[m], ls="none", marker="o", ms=4, color=_session_colour(int(s)))
        ax2.plot(r[m], res[m] - mod[m], ls="none", marker="o", ms=4, color=_session_colour(int(s)))
    extra = []
    if np.isfinite(mod).any():
        from matplotlib.lines import Line2D

        ax.plot(*_model_curve(r, mod), color="#1f2328", lw=1.2)
        extra = [(Line2D([], [], color="#1f2328", lw=1.2), "model")]
    b = _block(instrument, "encoder")
    ax.set_title(f"residual without the eccentricity: rms {_fmt(_rms(res), '.2f')}″; model e = "
                 f"{_fmt(b.get('eccentricity_arcsec'), '.2f')}″, phase {_fmt(b.get('eccentricity_phase_deg'), '.2f')}°",
                 fontsize=8.5)
    ax2.set_title(f"residual after the model: rms {_fmt(_rms(res - mod), '.2f')}″", fontsize=8.5)
    ax.set_ylabel("residual [″]", fontsize=8)
    ax2.set_ylabel("residual − model [″]", fontsize=8)
    ax2.set_xlabel("ROTATANG [deg]", fontsize=8)
    ax2.set_xlim(-5, 365)
    ax2.set_xticks(np.arange(0, 361, 45))
    for a in (ax, ax2):
        a.axhline(0.0, color="#57606a", lw=0.8, zorder=0)
        a.grid(True, color="#eaeef2", lw=0.6)
        a.tick_params(labelsize=7)
    _session_legend(fig, instrument, [int(s) for s in np.unique(sessions)], extra)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    caption = ("Each calibration frame's encoder residual (what is left of its ROTATANG after the turn and the "
               "session's offset, compared with the astrometric position angle of the image +y axis; in arcsec; "
               "colour: session) against ROTATANG, with the fitted eccentricity a·cos R + b·sin R = e·sin(R − "
               "phase) (line). Bottom: what is left after the model: noise, no wave over the turn.")
    return _make("calib_encoder", "Encoder residuals", caption, fig)


# --- axis pixel ---------------------------------------------------------------------------

def _time_axis(seconds: np.ndarray) -> tuple[np.ndarray, str]:
    """Times as hours (span < 2 days) or days since the first readable one, and the axis label;
    the row number when no time can be read."""
    if not np.isfinite(seconds).any():
        return np.arange(seconds.size, dtype=float) + 1, "pair (the epochs cannot be read)"
    t0 = float(np.nanmin(seconds))
    span = float(np.nanmax(seconds)) - t0
    from datetime import datetime, timezone

    first = datetime.fromtimestamp(t0, timezone.utc).strftime("%Y-%m-%d %H:%M")
    if span < 2 * 86400.0:
        return (seconds - t0) / 3600.0, f"hours since {first} UTC"
    return (seconds - t0) / 86400.0, f"days since {first} UTC"


def _fig_calib_axis_pixel(instrument: dict) -> ReportFigure | None:
    """Axis pixel: x_px and y_px of each pair's rotation axis on the sensor against time."""
    rows = _diag_rows(instrument, "axis_pixels")
    c = _columns(rows, ("x_px", "y_px"))
    if not rows or not (np.isfinite(c["x_px"]) | np.isfinite(c["y_px"])).any():
        return None
    t, label = _time_axis(np.array([_utc_seconds(r.get("epoch_utc")) for r in rows], dtype=float))
    sessions = _session_numbers(rows)
    b = _block(instrument, "axis_pixel")
    fig = _figure(8.6, 6.0)
    axes = fig.subplots(2, 1, sharex=True)
    for ax, a in zip(axes, "xy"):
        v = c[f"{a}_px"]
        for s in np.unique(sessions):
            m = (sessions == s) & np.isfinite(v) & np.isfinite(t)
            ax.plot(t[m], v[m], ls="none", marker="o", ms=4, color=_session_colour(int(s)))
        mean = _num(b.get(f"mean_{a}_px"))
        if math.isfinite(mean):
            ax.axhline(mean, color="#57606a", lw=0.9, ls="--", zorder=0)
        ax.set_ylabel(f"axis {a} [px]", fontsize=8)
        ax.set_title(f"{a}: mean {_fmt(mean, '.2f')} px, scatter {_fmt(b.get(f'scatter_{a}_px'), '.3f')} px, "
                     f"drift {_fmt(b.get(f'drift_{a}_px_per_day'), '+.3f')} ± "
                     f"{_fmt(b.get(f'sigma_drift_{a}_px_per_day'), '.3f')} px/day", fontsize=8.5)
        ax.grid(True, color="#eaeef2", lw=0.6)
        ax.tick_params(labelsize=7)
        ax.ticklabel_format(axis="y", useOffset=False)
    axes[1].set_xlabel(label, fontsize=8)
    from matplotlib.lines import Line2D

    _session_legend(fig, instrument, [int(s) for s in np.unique(sessions)],
                    [(Line2D([], [], color="#57606a", lw=0.9, ls="--"), "mean")])
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    caption = ("The pixel of the rotation axis on the sensor (x = column, y = row, origin 0) from each "
               "opposite pair of the calibration sessions (colour: session) against the pair's epoch; dashed: "
               "the mean. A stable axis stays within its scatter; a jump between sessions or a drift means "
               "the camera moved on the rotation stage.")
    return _make("calib_axis_pixel", "Axis pixel over time", caption, fig)


def build_calibration_figures(instrument: dict) -> tuple[list[ReportFigure], list[tuple[str, str]]]:
    """The figures of an instrument calibration's diagnostics (docs/calibration.md), and notes for
    those without data: tiltmeter, camera residual field, encoder residuals, axis pixel."""
    notes = _Notes()
    figs: list[ReportFigure] = []
    for builder, key, title, missing in (
        (_fig_calib_tilt, "tiltmeter", "Tiltmeter against the astrometric tilt",
         "No pair readings to draw (diagnostics.tilt_pairs is empty)."),
        (_fig_calib_camera, "camera", "Camera residual field",
         "No residual field to draw (diagnostics.camera_field is empty)."),
        (_fig_calib_encoder, "encoder", "Encoder residuals",
         "No encoder residuals to draw (diagnostics.encoder_frames is empty)."),
        (_fig_calib_axis_pixel, "axis_pixel", "Axis pixel over time",
         "No axis pixels to draw (diagnostics.axis_pixels is empty)."),
    ):
        f = builder(instrument)
        figs.append(f) if f else notes.add(title, _not_drawn(instrument, key, missing))
    return figs, notes.items


def build_calibration_section(instrument: dict | str | os.PathLike) -> CalibrationSection:
    """The calibration section of a report from an instrument calibration (a dictionary, or the
    path of an ``instrument.json``, read and checked with its sha256)."""
    sha = file = None
    if isinstance(instrument, (str, os.PathLike)):
        file = str(instrument)
        instrument, sha = _read_instrument(instrument)
    else:
        _check_instrument(instrument, None)
    figs, notes = build_calibration_figures(instrument)
    return CalibrationSection(instrument, figs, notes, sha, file)


# ------------------------------------------------------------------------------------------
# HTML
# ------------------------------------------------------------------------------------------

_CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:0;color:#1f2328;background:#f6f8fa}
main{max-width:1180px;margin:0 auto;padding:16px 24px 48px;background:#fff}
h1{font-size:1.45em;margin:.4em 0 .1em}h3{font-size:1.0em;margin:1.3em 0 .3em}h2{font-size:1.15em;margin:1.6em 0 .3em;border-bottom:1px solid #d0d7de;padding-bottom:.2em}
.sub{color:#57606a;font-size:.9em;margin:0 0 1em}
table{border-collapse:collapse;font-size:.88em;margin:.4em 0}
td,th{border:1px solid #d0d7de;padding:3px 8px;text-align:right;white-space:nowrap}
th{background:#f6f8fa}td.l,th.l{text-align:left}
table.summary td,table.summary th{font-size:1.05em;padding:5px 10px}
table.summary td.big{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:1.1em}
.warn{background:#fff8c5;border:1px solid #d4a72c;padding:6px 12px;border-radius:6px}
.ok{background:#dafbe1;border:1px solid #4ac26b;padding:6px 12px;border-radius:6px}
.warn li{margin:.2em 0}
figure{margin:.6em 0 1.4em}figure img{max-width:100%;height:auto;border:1px solid #eaeef2}
figcaption{color:#57606a;font-size:.88em;max-width:62em;margin-top:.3em}
.note{color:#57606a;font-size:.9em}
tr.bad td{color:#cf222e}
nav{font-size:.85em;margin:.6em 0}nav a{margin-right:.9em;color:#0969da;text-decoration:none}
footer{color:#57606a;font-size:.8em;margin-top:2em}
code{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:.95em}
table.settings td{white-space:normal;max-width:60em;word-break:break-word}
"""


def _e(v: Any) -> str:
    return html.escape("" if v is None else str(v))


def _sigma_explained(result: dict) -> str:
    """One paragraph: how the σ per axis was found (docs/method.md §8)."""
    u = result.get("uncertainty")
    if not isinstance(u, dict):   # results of dzc < 0.2
        return (f"scatter of the pairs {_fmt(result.get('scatter_sigma_latitude_arcsec'))}″ / "
                f"{_fmt(result.get('scatter_sigma_longitude_arcsec'))}″, formal "
                f"{_fmt(result.get('formal_sigma_latitude_arcsec'))}″ / {_fmt(result.get('formal_sigma_longitude_arcsec'))}″ "
                "(latitude / longitude)")
    b, w = u.get("between_pairs") or {}, u.get("within_pairs") or {}
    txt = (f"σ per axis (latitude / longitude) from {u.get('pairs')} pair(s): one pair's σ estimated at "
           f"{_fmt(u.get('pair_sigma_latitude_arcsec'))}″ / {_fmt(u.get('pair_sigma_longitude_arcsec'))}″ from the "
           f"pairs' scatter ({_fmt(b.get('s_latitude_arcsec'))}″ / {_fmt(b.get('s_longitude_arcsec'))}″, {b.get('dof', 0)} dof), "
           f"the scatter of their axis pixels ({_fmt(w.get('s_latitude_arcsec'))}″ / {_fmt(w.get('s_longitude_arcsec'))}″, "
           f"{w.get('dof', 0)} dof) and the a-priori {_fmt(u.get('prior_pair_sigma_arcsec'), '.2f')}″ worth "
           f"{_fmt(u.get('prior_dof'), 'g')} pairs; Student's t for {_fmt(u.get('dof_latitude'), '.0f')} / "
           f"{_fmt(u.get('dof_longitude'), '.0f')} dof makes ±3σ a 99.73 % interval; formal σ "
           f"{_fmt(u.get('formal_sigma_latitude_arcsec'))}″ / {_fmt(u.get('formal_sigma_longitude_arcsec'))}″; floor "
           f"{_fmt(u.get('floor_arcsec'))}″")
    if _num(u.get("systematic_latitude_arcsec"), 0.0) > 0:
        txt += f"; assumed level {_fmt(u.get('systematic_latitude_arcsec'), 'g')}″ per axis (no tilt readings)"
    txt += "; axes pooled (they agree)" if u.get("pooled") else "; axes separate"
    return txt


def _joint_solution(result: dict) -> dict | None:
    """The joint adjustment of all frames (``result["joint"]``) when it holds a solution, else None
    (absent, null, or the all-zero placeholder)."""
    joint = result.get("joint")
    if not isinstance(joint, dict):
        return None
    jla, jlo = joint.get("astronomical_latitude_deg"), joint.get("astronomical_longitude_deg")
    if not (_is_number(jla) and _is_number(jlo)) or (jla == 0.0 and jlo == 0.0):
        return None
    return joint


def _joint_summary_rows(result: dict) -> list[tuple[str, str, str, str]]:
    """Summary rows of the joint adjustment: Φ, Λ with their σ and the difference joint − pair mean."""
    joint = _joint_solution(result)
    if joint is None:
        return []
    lat0, lon0 = float(result["astronomical_latitude_deg"]), float(result["astronomical_longitude_deg"])
    jla, jlo = float(joint["astronomical_latitude_deg"]), float(joint["astronomical_longitude_deg"])
    d_e, d_n = _pair_offset_arcsec(joint, lat0, lon0)
    d_n = round(_num(joint.get("minus_pair_mean_latitude_arcsec"), d_n), 3) + 0.0   # no "-0.000"
    d_e = round(_num(joint.get("minus_pair_mean_longitude_arcsec"), d_e), 3) + 0.0
    return [
        ("Joint adjustment of all frames: Φ", f"{jla:.8f}°", format_dms(jla),
         f"± {_fmt(joint.get('sigma_latitude_arcsec'))}″ (joint − pair mean {_fmt(d_n, '+.3f')}″)"),
        ("Joint adjustment of all frames: Λ", f"{jlo:.8f}°", format_dms(jlo),
         f"± {_fmt(joint.get('sigma_longitude_arcsec'))}″ (joint − pair mean {_fmt(d_e, '+.3f')}″ as arc)"),
    ]


def _summary_html(result: dict) -> str:
    lat, lon = float(result["astronomical_latitude_deg"]), float(result["astronomical_longitude_deg"])
    s_lat, s_lon = _num(result.get("sigma_latitude_arcsec")), _num(result.get("sigma_longitude_arcsec"))
    pairs = _pairs(result)
    n_used = sum(1 for p in pairs if p.get("used", True))
    frames = _frames(result)
    n_ok = sum(1 for f in frames if not _is_dropped(f))
    cat = result.get("catalog") or {}
    rows = [
        ("Astronomical latitude Φ (mean of the pairs)", f"{lat:.8f}°", format_dms(lat), f"± {_fmt(s_lat)}″"),
        ("Astronomical longitude Λ (east +, mean of the pairs)", f"{lon:.8f}°", format_dms(lon),
         f"± {_fmt(s_lon)}″ (as arc, Λ·cos Φ)"),
    ]
    rows += _joint_summary_rows(result)
    rows += [
        ("Deflection ξ = Φ − φ (north–south)", f"{_fmt(result.get('xi_arcsec'), '+.3f')}″", "",
         f"± {_fmt(s_lat)}″"),
        ("Deflection η = (Λ − λ)·cos φ (east–west)", f"{_fmt(result.get('eta_arcsec'), '+.3f')}″", "",
         f"± {_fmt(s_lon)}″"),
    ]
    rows += _model_rows(result, s_lat, s_lon)
    glat, glon = _num(result.get("geodetic_latitude_deg")), _num(result.get("geodetic_longitude_deg"))
    rows += [
        ("Geodetic latitude φ (GNSS, header)", _fmt(glat, ".8f", "°"), format_dms(glat), ""),
        ("Geodetic longitude λ (GNSS, header)", _fmt(glon, ".8f", "°"), format_dms(glon), ""),
        ("Ellipsoidal height h", _fmt(result.get("geodetic_height_m"), ".2f", " m"), "", ""),
    ]
    out = ['<table class="summary"><tr><th class="l">quantity</th><th>value</th><th>d m s</th><th>σ (1σ)</th></tr>']
    for name, v, dms, sig in rows:
        out.append(f'<tr><td class="l">{_e(name)}</td><td class="big">{_e(v)}</td><td class="big">{_e(dms)}</td>'
                   f'<td>{_e(sig)}</td></tr>')
    out.append("</table>")
    sc = _sigma_explained(result)
    details = [
        ("Pairs used", f"{n_used} of {len(pairs)} opposite pairs"),
        ("Frames", f"{n_ok} of {len(frames)} used" if frames else "—"),
        ("Mean epoch (UTC)", result.get("epoch_utc") or "—"),
        ("σ", sc),
        ("Catalogue", f"{cat.get('name', '—')}" + (f" ({cat['stars']:,} stars)" if _is_number(cat.get("stars")) else "")),
        ("Software", f"dzc {result.get('software_version', '?')}, result created {result.get('created_utc', '?')}"),
    ]
    out.append('<table class="details">')
    for k, v in details:
        out.append(f'<tr><th class="l">{_e(k)}</th><td class="l">{_e(v)}</td></tr>')
    out.append("</table>")
    return "\n".join(out)


def _warnings_html(result: dict) -> str:
    warns = [w for w in (result.get("warnings") or []) if w]
    frames = _frames(result)
    dropped = [f"{_short(f.get('file', '?'))}: {f.get('status')}" for f in frames if _is_dropped(f)]
    rejected = ["–".join(_short(x) for x in (p.get("frames") or [])) for p in _pairs(result) if not p.get("used", True)]
    items = [_e(w) for w in warns]
    if dropped:
        items.append("Frames dropped: " + _e("; ".join(dropped)))
    if rejected:
        items.append("Pairs rejected from the mean: " + _e(", ".join(rejected)))
    if not items:
        return '<p class="ok">No warnings: all frames and pairs were used.</p>'
    return '<div class="warn"><ul>' + "".join(f"<li>{i}</li>" for i in items) + "</ul></div>"


def _frames_table(result: dict) -> str:
    frames = _frames(result)
    if not frames:
        return '<p class="note">No frames listed.</p>'
    head = ("<tr><th>#</th><th class='l'>file</th><th class='l'>mid-exposure (UTC)</th><th>rotation</th>"
            "<th>detected</th><th>identified</th><th>filled</th><th>rms [″]</th><th>tilt x [″]</th>"
            "<th>tilt y [″]</th><th>scale [″/px]</th><th>false-match p</th><th class='l'>status</th></tr>")
    out = ["<table>", head]
    for i, f in enumerate(frames):
        ident = f.get("identification") or {}
        plate = f.get("plate") or {}
        fmp = _num(ident.get("false_match_probability"))
        cls = ' class="bad"' if _is_dropped(f) else ""
        out.append(
            f"<tr{cls}><td>{i + 1}</td><td class='l'>{_e(f.get('file'))}</td><td class='l'>{_e(f.get('t_mid_utc'))}</td>"
            f"<td>{_rot_cell(f.get('rotation_deg'))}</td><td>{_e(f.get('stars_detected', '—'))}</td>"
            f"<td>{_e(f.get('stars_identified', '—'))}</td><td>{_e(f.get('stars_filled', '—'))}</td>"
            f"<td>{_fmt(f.get('rms_arcsec'))}</td><td>{_fmt(f.get('tilt_x_arcsec'), '+.2f')}</td>"
            f"<td>{_fmt(f.get('tilt_y_arcsec'), '+.2f')}</td><td>{_fmt(plate.get('scale_arcsec_per_px'), '.4f')}</td>"
            f"<td>{'—' if not math.isfinite(fmp) else f'{fmp:.1e}'}</td><td class='l'>{_e(f.get('status', ''))}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def _rot_cell(value_deg: Any) -> str:
    """A rotation for the frames table: two decimals in [0°, 360°), "—" when absent."""
    text = _wrap_deg_for_display(value_deg, 2)
    return text if text == "—" else text + "°"


def _pairs_table(result: dict) -> str:
    pairs = _pairs(result)
    if not pairs:
        return '<p class="note">No pairs listed.</p>'
    lat0 = float(result["astronomical_latitude_deg"])
    lon0 = float(result["astronomical_longitude_deg"])
    number = {str(f.get("file")): i + 1 for i, f in enumerate(_frames(result))}
    head = ("<tr><th>#</th><th class='l'>frames</th><th>Φ − mean [″]</th><th>(Λ − mean)·cos Φ [″]</th><th>axis x [px]</th>"
            "<th>axis y [px]</th><th>tilt corr. lat [″]</th><th>tilt corr. lon [″]</th><th>stars</th>"
            "<th>rms [″]</th><th class='l'>used</th></tr>")
    out = ["<table>", head]
    for p in pairs:
        de, dn = _pair_offset_arcsec(p, lat0, lon0)
        stars = p.get("stars_used") or []
        rms = p.get("rms_arcsec") or []
        used = p.get("used", True)
        cls = "" if used else ' class="bad"'
        out.append(
            f"<tr{cls}><td>{_e('+'.join(str(number.get(str(x), '?')) for x in (p.get('frames') or [])))}</td>"
            f"<td class='l'>{_e(' + '.join(_short(x) for x in (p.get('frames') or [])))}</td>"
            f"<td>{_fmt(dn, '+.3f')}</td><td>{_fmt(de, '+.3f')}</td><td>{_fmt(p.get('axis_x_px'), '.2f')}</td>"
            f"<td>{_fmt(p.get('axis_y_px'), '.2f')}</td><td>{_fmt(p.get('tilt_correction_lat_arcsec'), '+.3f')}</td>"
            f"<td>{_fmt(p.get('tilt_correction_lon_arcsec'), '+.3f')}</td>"
            f"<td>{_e(' / '.join(str(s) for s in stars))}</td>"
            f"<td>{_e(' / '.join(_fmt(r) for r in rms))}</td><td class='l'>{'yes' if used else 'no'}</td></tr>")
    out.append("</table>")
    joint = _joint_solution(result)
    if joint is not None:
        out.append(
            "<p class='note'>Joint adjustment of all frames: Φ = "
            f"{_fmt(joint.get('astronomical_latitude_deg'), '.8f')}° ± {_fmt(joint.get('sigma_latitude_arcsec'))}″, "
            f"Λ = {_fmt(joint.get('astronomical_longitude_deg'), '.8f')}° ± {_fmt(joint.get('sigma_longitude_arcsec'))}″; "
            f"minus the pair mean: {_fmt(joint.get('minus_pair_mean_latitude_arcsec'), '+.3f')}″ in latitude, "
            f"{_fmt(joint.get('minus_pair_mean_longitude_arcsec'), '+.3f')}″ in longitude.</p>")
    return "\n".join(out)


#: the result keys listed in the "Processing" section, in this order
_SETTINGS_KEYS = ("session", "pixel_origin", "settings", "catalog", "eop", "meteo", "tilt", "defects",
                  "calibration", "instrument_calibration", "part", "timing_s")

#: at most this many elements of a list are shown in the "Processing" section
_LIST_ITEMS_SHOWN = 5

#: nested dicts in the "Processing" section are flattened down to this depth
_SETTINGS_MAX_DEPTH = 4


def _scalar_text(v: Any) -> str:
    """A setting's value as plain text: None → "—", booleans yes/no, floats to 6 significant digits."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _list_text(values: list, max_items: int = _LIST_ITEMS_SHOWN) -> str:
    """A list shortened to its first ``max_items`` elements: ``1, 2, 3, … (20 in all)``; elements that
    are short lists of numbers are written ``[x, y]``, longer lists and dicts are only counted."""
    if not values:
        return "(none)"

    def one(v: Any) -> str:
        if isinstance(v, dict):
            return f"{{{len(v)} entries}}"
        if isinstance(v, (list, tuple)):
            if len(v) <= 4 and not any(isinstance(e, (dict, list, tuple)) for e in v):
                return "[" + ", ".join(_scalar_text(e) for e in v) + "]"   # e.g. a pixel [x, y]
            return f"[{len(v)} items]"
        return _scalar_text(v)

    shown = ", ".join(one(v) for v in values[:max_items])
    return shown if len(values) <= max_items else f"{shown}, … ({len(values)} in all)"


def _flatten_settings(value: Any, prefix: str, depth: int = 0) -> list[tuple[str, str]]:
    """(dotted key, text) rows of a value: nested dicts become ``a.b.c`` keys, lists are shortened."""
    if isinstance(value, dict):
        if not value:
            return [(prefix, "(none)")]
        if depth >= _SETTINGS_MAX_DEPTH:
            return [(prefix, f"{{{len(value)} entries}}")]
        rows: list[tuple[str, str]] = []
        for k in value:
            rows += _flatten_settings(value[k], f"{prefix}.{k}" if prefix else str(k), depth + 1)
        return rows
    if isinstance(value, (list, tuple)):
        return [(prefix, _list_text(list(value)))]
    return [(prefix, _scalar_text(value))]


def _settings_rows(result: dict) -> list[tuple[str, str]]:
    """The rows of the "Processing" section: the settings-like keys of the result, flattened."""
    rows: list[tuple[str, str]] = []
    for key in _SETTINGS_KEYS:
        if key in result:
            rows += _flatten_settings(result[key], key)
    return rows


def _settings_html(result: dict) -> str:
    """The "Processing" section: a two-column table (dotted key, value), HTML-escaped."""
    rows = _settings_rows(result)
    if not rows:
        return '<p class="note">The result lists no processing settings.</p>'
    out = ['<table class="settings"><tr><th class="l">setting</th><th class="l">value</th></tr>']
    for k, v in rows:
        out.append(f"<tr><th class='l'><code>{_e(k)}</code></th><td class='l'>{_e(v)}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


# --- the instrument calibration's section -------------------------------------------------

#: the estimates shown per block: (quantity, key, key of its σ or None, format, unit); a row is
#: left out when the block has no such key, "—" when the key is null.  Format "s": text,
#: "yes/no": a boolean.
_CALIB_ROWS: dict[str, tuple[tuple[str, str, str | None, str, str], ...]] = {
    "tiltmeter": (
        ("scale x", "scale_x", "sigma_scale_x", ".4f", ""),
        ("scale y", "scale_y", "sigma_scale_y", ".4f", ""),
        ("angle of the meter's axes to the image axes", "axes_angle_deg", "sigma_axes_angle_deg", "+.3f", "°"),
        ("non-orthogonality of the meter's axes", "nonorthogonality_deg", "sigma_nonorthogonality_deg", "+.3f", "°"),
        ("rms of the calibrated residuals", "rms_residual_arcsec", None, ".3f", "″"),
        ("span of the astrometric tilts", "tilt_span_arcsec", None, ".1f", "″"),
    ),
    "camera": (
        ("model", "model", None, "s", ""),
        ("plate model of each frame", "plate_model", None, "s", ""),
        ("radial k1", "radial_k1_px2", "sigma_radial_k1_px2", ".3e", " px⁻²"),
        ("principal point x", "principal_x_px", "sigma_principal_x_px", ".2f", " px"),
        ("principal point y", "principal_y_px", "sigma_principal_y_px", ".2f", " px"),
        ("scale", "scale_arcsec_per_px", "sigma_scale_arcsec_per_px", ".5f", "″/px"),
        ("rms of the star residuals before", "rms_before_arcsec", None, ".3f", "″"),
        ("rms of the star residuals after", "rms_after_arcsec", None, ".3f", "″"),
        ("largest correction", "max_correction_px", None, ".3f", " px"),
    ),
    "encoder": (
        ("eccentricity e", "eccentricity_arcsec", "sigma_eccentricity_arcsec", ".2f", "″"),
        ("phase of the eccentricity", "eccentricity_phase_deg", "sigma_eccentricity_phase_deg", ".2f", "°"),
        ("rms of the residuals before", "rms_residual_before_arcsec", None, ".2f", "″"),
        ("rms of the residuals after", "rms_residual_arcsec", None, ".2f", "″"),
    ),
    "axis_pixel": (
        ("mean x", "mean_x_px", None, ".2f", " px"),
        ("mean y", "mean_y_px", None, ".2f", " px"),
        ("scatter x", "scatter_x_px", None, ".3f", " px"),
        ("scatter y", "scatter_y_px", None, ".3f", " px"),
        ("drift x", "drift_x_px_per_day", "sigma_drift_x_px_per_day", "+.3f", " px/day"),
        ("drift y", "drift_y_px_per_day", "sigma_drift_y_px_per_day", "+.3f", " px/day"),
        ("stable", "stable", None, "yes/no", ""),
        ("χ² test of the sessions' axis pixels, p", "chi2_p", None, ".3f", ""),
    ),
    "reference": (
        ("bias of the latitude", "bias_latitude_arcsec", "sigma_bias_latitude_arcsec", "+.3f", "″"),
        ("bias of the longitude (as arc)", "bias_longitude_arcsec", "sigma_bias_longitude_arcsec", "+.3f", "″"),
        ("clock offset", "clock_offset_s", "sigma_clock_offset_s", "+.4f", " s"),
        ("ξ of the reference station (given)", "xi_arcsec", None, "+.3f", "″"),
        ("η of the reference station (given)", "eta_arcsec", None, "+.3f", "″"),
        ("ξ measured", "measured_xi_arcsec", None, "+.3f", "″"),
        ("η measured", "measured_eta_arcsec", None, "+.3f", "″"),
    ),
}

#: keys of a block that are not estimates (never listed as extra rows of the reference block)
_CALIB_META_KEYS = {"determined", "reason", "model", "n_frames", "n_pairs", "n_sessions", "n_stars", "direction"}


def _calib_value(v: Any, fmt: str, unit: str) -> str:
    if fmt == "s":
        return "—" if v is None else str(v)
    if fmt == "yes/no":
        return "—" if v is None else ("yes" if v else "no")
    return _fmt(v, fmt, unit)


def _calib_rows(key: str, b: dict) -> list[tuple[str, str, str]]:
    """(quantity, value, σ) rows of a determined block; for the reference block (its content is
    free) also every other number it has, by its key."""
    rows = []
    for label, k, sk, fmt, unit in _CALIB_ROWS.get(key, ()):
        if k in b:
            sig = f"± {_fmt(b.get(sk), fmt.lstrip('+'), unit)}" if sk and b.get(sk) is not None else ""
            rows.append((label, _calib_value(b.get(k), fmt, unit), sig))
    if key == "reference":
        shown = {k for _, k, sk, _, _ in _CALIB_ROWS["reference"]} | {sk for *_, sk, _, _ in _CALIB_ROWS["reference"]}
        for k, v in b.items():
            if k not in shown and k not in _CALIB_META_KEYS and not k.startswith("sigma_") and _is_number(v):
                sig = b.get(f"sigma_{k}")
                rows.append((k, f"{v:.6g}", f"± {sig:.3g}" if _is_number(sig) else ""))
    return rows


def _block_heading(title: str, b: dict) -> str:
    counts = [f"{b[k]} {k[2:]}" for k in ("n_frames", "n_pairs", "n_sessions", "n_stars") if _is_number(b.get(k))]
    state = "determined" if b.get("determined") else "not determined (not applied)"
    text = f"{title}: {state}" + (f", {', '.join(counts)}" if counts else "")
    reason = f"<br><span class='note'>{_e(b.get('reason'))}</span>" if b.get("reason") else ""
    return f"<tr><th class='l' colspan='3'>{_e(text)}{reason}</th></tr>"


def _calibration_table_html(instrument: dict) -> str:
    """The estimates of each block with their σ, and per block whether it was determined and
    from how many frames."""
    out = ['<table class="calibration"><tr><th class="l">quantity</th><th>value</th><th>σ (1σ)</th></tr>']
    for key, title in _CALIB_BLOCKS:
        b = instrument.get(key)
        if not isinstance(b, dict):
            if key != "reference":
                out.append(f"<tr><th class='l' colspan='3'>{_e(title)}: not in the calibration</th></tr>")
            continue
        out.append(_block_heading(title, b))
        if not b.get("determined"):
            continue
        for label, value, sig in _calib_rows(key, b):
            out.append(f"<tr><td class='l'>{_e(label)}</td><td>{_e(value)}</td><td>{_e(sig)}</td></tr>")
    out.append("</table>")
    if not isinstance(instrument.get("reference"), dict):
        out.append("<p class='note'>No reference deflection was given ('dzc calibrate … --reference-deflection "
                   "XI,ETA'): no bias of the latitude and longitude, no clock offset.</p>")
    return "\n".join(out)


def _undetermined_html(instrument: dict) -> str:
    """The calibration's ``undetermined`` list (what, why), and the blocks not determined."""
    li = []
    for u in (instrument.get("undetermined") or []):
        if isinstance(u, dict):
            li.append(f"<li><b>{_e(u.get('what', '?'))}</b>: {_e(u.get('why', ''))}</li>")
        elif u:
            li.append(f"<li>{_e(u)}</li>")
    for key, title in _CALIB_BLOCKS:
        b = instrument.get(key)
        if isinstance(b, dict) and not b.get("determined"):
            li.append(f"<li><b>{_e(title)}</b> ({_e(key)}): not determined, not applied — "
                      f"{_e(b.get('reason') or 'no reason given')}</li>")
    if not li:
        return "<p class='ok'>Every quantity of the calibration was determined.</p>"
    return "<div class='warn'><ul>" + "".join(li) + "</ul></div>"


def _calib_sessions_table(instrument: dict) -> str:
    sessions = [s for s in (instrument.get("sessions") or []) if isinstance(s, dict)]
    if not sessions:
        return "<p class='note'>The calibration lists no sessions.</p>"
    head = ("<tr><th>#</th><th class='l'>source</th><th class='l'>frames (first – last)</th><th class='l'>start (UTC)</th>"
            "<th class='l'>end (UTC)</th><th>frames</th><th>pairs</th><th>station</th><th>latitude</th>"
            "<th>longitude</th><th>axis tilt E [″]</th><th>axis tilt N [″]</th><th>tilt zero x [″]</th>"
            "<th>tilt zero y [″]</th></tr>")
    out = ["<table>", head]
    for s in sessions:
        out.append(
            f"<tr><td>{_e(s.get('index', ''))}</td><td class='l'>{_e(s.get('source', ''))}</td>"
            f"<td class='l'>{_e(s.get('first_frame', ''))} – {_e(s.get('last_frame', ''))}</td>"
            f"<td class='l'>{_e(s.get('start_utc', ''))}</td><td class='l'>{_e(s.get('end_utc', ''))}</td>"
            f"<td>{_e(s.get('frames', '—'))}</td><td>{_e(s.get('pairs', '—'))}</td><td>{_e(s.get('station', '—'))}</td>"
            f"<td>{_fmt(s.get('site_lat_deg'), '.5f', '°')}</td><td>{_fmt(s.get('site_lon_deg'), '.5f', '°')}</td>"
            f"<td>{_fmt(s.get('axis_tilt_east_arcsec'), '+.2f')}</td><td>{_fmt(s.get('axis_tilt_north_arcsec'), '+.2f')}</td>"
            f"<td>{_fmt(s.get('tilt_zero_x_arcsec'), '+.2f')}</td><td>{_fmt(s.get('tilt_zero_y_arcsec'), '+.2f')}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def _calibration_status(result: dict, sec: CalibrationSection) -> tuple[str, str]:
    """(CSS class, sentence): was the result solved with the calibration shown?  The sha256 the
    result records (``instrument_calibration.sha256``) against that of the file's bytes."""
    ic = result.get("instrument_calibration")
    if not isinstance(ic, dict) or not ic:
        return "note", "This result was solved without an instrument calibration."
    used = str(ic.get("sha256") or "").strip().lower()
    if sec.sha256 is None:
        return "note", (f"This result was solved with an instrument calibration (sha256 {used or 'not recorded'}); "
                        "the calibration shown was given as a dictionary, not a file, so the two are not compared.")
    if used == sec.sha256:
        return "ok", f"This result was solved with this calibration (sha256 {sec.sha256})."
    return "warn", (f"This result was solved with another calibration (sha256 {used or 'not recorded'}, file "
                    f"{ic.get('file') or '?'}, created {ic.get('created_utc') or '?'}); the calibration shown is "
                    f"{sec.file} (sha256 {sec.sha256}), created {sec.instrument.get('created_utc') or '?'}.")


def _calibration_status_html(result: dict, sec: CalibrationSection) -> str:
    cls, text = _calibration_status(result, sec)
    ic = result.get("instrument_calibration") if isinstance(result.get("instrument_calibration"), dict) else {}
    items = []
    if ic.get("applied"):
        items.append("Applied in the solve: " + ", ".join(str(a) for a in ic["applied"]) + ".")
    changes = ic.get("changes") if isinstance(ic.get("changes"), dict) else {}
    items += [f"{k}: {v}" for k, v in changes.items()]
    tag = "p" if cls == "note" else "div"
    body = f"<{tag} class='{cls}' data-calibration-status='{cls}'>{_e(text)}"
    if items:
        body += "<ul>" + "".join(f"<li>{_e(i)}</li>" for i in items) + "</ul>"
    return body + f"</{tag}>"


def _figure_html(f: ReportFigure, heading: str = "h2") -> str:
    b64 = base64.b64encode(f.png).decode("ascii")
    return (f'<{heading} id="fig-{f.name}">{_e(f.title)}</{heading}>\n'
            f'<figure data-figure="{f.name}"><img alt="{_e(f.title)}" width="{f.width_px}" '
            f'height="{f.height_px}" src="data:image/png;base64,{b64}">'
            f"<figcaption>{_e(f.caption)}</figcaption></figure>")


def _calibration_section_html(sec: CalibrationSection, result: dict | None = None) -> str:
    """The "Instrument calibration" section (its h2 heading included); with a result, first
    whether the result was solved with this calibration."""
    inst = sec.instrument
    src = f"<code>{_e(sec.file)}</code>, " if sec.file else ""
    parts = ['<h2 id="instrument">Instrument calibration</h2>',
             f"<p class='sub'>{src}created {_e(inst.get('created_utc') or '?')} by {_e(inst.get('software') or '?')}, "
             f"format {_e(inst.get('format'))} {_e(inst.get('format_version'))}"
             + (f", sha256 <code>{_e(sec.sha256)}</code>" if sec.sha256 else "") + "</p>"]
    if result is not None:
        parts.append(_calibration_status_html(result, sec))
    parts += [_calibration_table_html(inst), '<h3 id="undetermined">Not determined</h3>', _undetermined_html(inst),
              '<h3 id="calibration-sessions">Calibration sessions</h3>', _calib_sessions_table(inst)]
    parts += [_figure_html(f, "h3") for f in sec.figures]
    parts += [f"<h3>{_e(t)}</h3><p class='note'>{_e(text)}</p>" for t, text in sec.notes]
    return "\n".join(parts)


def _instrument_title(sec: CalibrationSection) -> str:
    ident = _block(sec.instrument, "instrument")
    names = [str(ident[k]) for k in ("telescope", "instrument") if ident.get(k)]
    return " / ".join(names) or (Path(sec.file).name if sec.file else "instrument")


def render_calibration_html(sec: CalibrationSection) -> str:
    """The calibration-only report (``dzc report instrument.json``) as one HTML string."""
    inst = sec.instrument
    title = f"dzc calibration report — {_instrument_title(sec)}"
    ident = _block(inst, "instrument")
    rows = [(k, ident.get(k)) for k in ident] + [("software", inst.get("software")),
                                                  ("created (UTC)", inst.get("created_utc"))]
    table = ['<table class="details">'] + [f"<tr><th class='l'>{_e(k)}</th><td class='l'>{_e(_scalar_text(v))}</td></tr>"
                                             for k, v in rows] + ["</table>"]
    nav = ['<a href="#identification">instrument</a>', '<a href="#instrument">estimates</a>',
           '<a href="#undetermined">not determined</a>', '<a href="#calibration-sessions">sessions</a>']
    nav += [f'<a href="#fig-{f.name}">{_e(f.title.lower())}</a>' for f in sec.figures]
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>{_e(title)}</title>", f"<style>{_CSS}</style></head><body><main>",
             f"<h1>{_e(title)}</h1>", "<nav>" + "".join(nav) + "</nav>",
             '<h2 id="identification">Instrument</h2>', "\n".join(table),
             _calibration_section_html(sec),
             "<footer>Written by dzc from an instrument calibration of 'dzc calibrate' (docs/calibration.md). "
             "Pixel coordinates: origin 0 = centre of the first pixel, x = column, y = row. σ are 1σ.</footer>",
             "</main></body></html>"]
    return "\n".join(parts)


def render_html(result: dict, figures: list[ReportFigure], notes: list[tuple[str, str]] = (), *,
                calibration: CalibrationSection | None = None) -> str:
    """The report as one HTML string (figures inlined as ``data:`` PNG URIs); with
    ``calibration`` (:func:`build_calibration_section`) its "Instrument calibration" section too."""
    session = str(result.get("session") or "session")
    parts_ = [q for q in Path(session).parts if q not in ("/", "\\")]
    title = f"dzc report — {'/'.join(parts_[-2:]) or session}"
    nav = ['<a href="#summary">summary</a>', '<a href="#warnings">warnings</a>']
    nav += [f'<a href="#fig-{f.name}">{_e(f.title.lower())}</a>' for f in figures]
    nav += ['<a href="#instrument">instrument calibration</a>'] if calibration is not None else []
    nav += ['<a href="#frames">frames</a>', '<a href="#pairs-table">pairs</a>', '<a href="#settings">settings</a>']
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title>",
        f"<style>{_CSS}</style></head><body><main>",
        f"<h1>{_e(title)}</h1>",
        f'<p class="sub">Session <code>{_e(session)}</code> · mean epoch {_e(result.get("epoch_utc", "—"))} UTC · '
        f'dzc {_e(result.get("software_version", "?"))}</p>',
        "<nav>" + "".join(nav) + "</nav>",
        '<h2 id="summary">Summary</h2>',
        _summary_html(result),
        '<h2 id="warnings">Warnings</h2>',
        _warnings_html(result),
    ]
    parts += [_figure_html(f) for f in figures]
    for t, text in notes:
        parts.append(f"<h2>{_e(t)}</h2><p class='note'>{_e(text)}</p>")
    if calibration is not None:
        parts.append(_calibration_section_html(calibration, result))
    parts += [
        '<h2 id="frames">Frames</h2>', _frames_table(result),
        '<h2 id="pairs-table">Opposite pairs</h2>', _pairs_table(result),
        '<h2 id="settings">Processing</h2>', _settings_html(result),
        f"<footer>Written by dzc {_e(result.get('software_version', '?'))}. Pixel coordinates: origin 0 = centre "
        "of the first pixel, x = column, y = row. Longitudes east-positive. σ are 1σ. Plate residuals: "
        "plate model − catalogue (sky east, north; turned into sensor x, y where so labelled).</footer>",
        "</main></body></html>",
    ]
    return "\n".join(parts)


def _load_study(path: Path) -> Any:
    """Read an approximate-position study's JSON (``dzc study approx-position … --json``)."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ReportError("no such study file", path=path) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReportError(f"cannot read the study (JSON expected): {exc}", path=path) from None


def _report_input(result: dict | str | os.PathLike) -> tuple[dict, str | None, str | None]:
    """The report's input read and checked: (dictionary, sha256 of the file or None, file or None).
    An instrument calibration (by its "format", not its name) is checked as one, anything else
    as a result."""
    if not isinstance(result, (str, os.PathLike)):
        if is_instrument(result):
            _check_instrument(result, None)
        else:
            _check_result(result, None)
        return result, None, None
    p = Path(result)
    obj, raw = _read_json(p, missing="no such result file",
                          expected=f"a result.json written by 'dzc solve' or {_INSTRUMENT_EXPECTED}")
    if is_instrument(obj):
        _check_instrument(obj, p)
        return obj, hashlib.sha256(raw).hexdigest(), str(p)
    _check_result(obj, p)
    return obj, None, str(p)


def _write_outputs(out: Path, text: str, figures: list[ReportFigure], png_dir) -> None:
    """The HTML file and the PNGs, each atomically; :class:`ReportError` naming the file on failure."""
    try:
        atomic_write_bytes(out, text.encode("utf-8"), mkdir=True)
        if png_dir is not None:
            pd = Path(png_dir)
            for f in figures:
                atomic_write_bytes(pd / f"{f.name}.png", f.png, mkdir=True)
    except OSError as exc:
        raise ReportError(f"cannot write the report: {exc.strerror or exc}",
                          path=getattr(exc, "filename", None) or out) from None
    except DzcError as exc:  # dzc._io.OutputError: a folder that cannot be written, a frame in the way
        why = exc.message[len("cannot write"):].strip() if exc.message.startswith("cannot write") else exc.message
        raise ReportError(f"cannot write the report {why}" if why.startswith("(") else
                          f"cannot write the report: {why}", path=exc.path or out) from None


def write_report(result: dict | str | os.PathLike, path: str | os.PathLike, *,
                 png_dir: str | os.PathLike | None = None, study: Any = None,
                 instrument: dict | str | os.PathLike | None = None) -> Path:
    """Write the self-contained HTML report of a solved session, or of an instrument calibration.

    Parameters
    ----------
    result:
        The result dictionary (``SessionResult.to_dict()``, docs/result.md), or the path of a
        ``result.json``.  An instrument calibration instead (its dictionary or the path of an
        ``instrument.json``, recognised by ``"format": "dzc-instrument"``) gives the
        calibration-only report.
    path:
        The HTML file to write (atomically: temporary file + rename).
    png_dir:
        If given, each figure is also written there as ``<name>.png`` (``pairs.png``,
        ``pairs_time.png``, ``stars_per_frame.png``, ``star_fields.png``, ``residuals.png``, ``tilt.png``,
        ``defects.png``, ``filled.png``, ``study.png``, ``calib_tiltmeter.png``, ``calib_camera.png``,
        ``calib_encoder.png``, ``calib_axis_pixel.png`` — those that have something to show).
    study:
        An approximate-position study: the dictionary of
        :func:`dzc.study.approx_position_study` or the path of its JSON
        (``dzc study approx-position … --json``); default ``result["study"]`` if present.
    instrument:
        An instrument calibration (docs/calibration.md): the path of an ``instrument.json``
        (read with :func:`load_instrument`; its sha256 is compared with the one the result was
        solved with) or its dictionary.  Adds the "Instrument calibration" section.

    Returns the path written.  Raises :class:`ReportError` for a result or a calibration that is
    not one; nothing is written then.
    """
    t0 = time.perf_counter()
    data, sha, file = _report_input(result)
    if is_instrument(data):
        if instrument is not None or study is not None:
            raise ReportError("is an instrument calibration: its report takes no --instrument or --study "
                              "(give a result.json for a session report)", path=file)
        sec = CalibrationSection(data, *build_calibration_figures(data), sha256=sha, file=file)
        figures, text = sec.figures, render_calibration_html(sec)
    else:
        sec = build_calibration_section(instrument) if instrument is not None else None
        if isinstance(study, (str, os.PathLike)):
            study = _load_study(Path(study))
        figures, notes = build_figures(data, study=study)
        text = render_html(data, figures, notes, calibration=sec)
        figures = figures + (sec.figures if sec is not None else [])
    out = Path(path)
    _write_outputs(out, text, figures, png_dir)
    import logging

    logging.getLogger("dzc").debug("report %s: %d figures in %.2f s", out, len(figures), time.perf_counter() - t0)
    return out
