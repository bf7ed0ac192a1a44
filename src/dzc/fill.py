"""Star-image filling from neighbouring frames (paper 001, section 3) and the cloud detector.

A frame partly covered by cloud loses stars.  Its two neighbours in the cycle (turned by ±45°,
some tens of seconds apart) saw most of the same sky.  Through the image-point trajectory
(:mod:`dzc.trajectory`) fitted on the stars common to the frame and a neighbour, each neighbour
star missing from the frame is predicted into it; predictions off the sensor are dropped
(eq. 9); where both neighbours predict a star, the mean is used (paper) — unless the two
predictions disagree by more than ``max_disagreement_px``, then the star is left out.

Library entry points
--------------------
- :func:`fill_frame` — fill one frame from its neighbours (paper's model, or the rigorous
  predictor through the neighbours' plate solutions: ``method="rigorous"``).
- :func:`needs_filling` — decide whether a frame needs it (too few identified stars against
  the neighbours' prediction, or a large region empty of stars where they predict many).
- :func:`read_star_csv`, :func:`write_filled_csv` — the star-list CSV files of the CLI
  (``dzc solve --identified-csv``): columns ``catalog_id, x, y`` (+ ``lon_deg, lat_deg,
  residual_arcsec`` and any others), lines starting with ``#`` are comments, pixel origin 0.

Frames are passed as dicts: ``{"ids": (N,), "xy": (N, 2)}`` plus, for the rigorous predictor,
``"plate"`` (pixel ⇄ ITRS direction, ``dzc.plate.PlateSolution``), ``"rotation_deg"`` (encoder)
and ``"t_mid"`` (astropy Time or seconds); the target needs ``"rotation_deg"`` and ``"t_mid"``.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .errors import FrameError, SolveError
from .geometry import wrap_deg
from .trajectory import Trajectory, axis_from_plates, fit_trajectory, on_sensor, rigorous_predict, sensor_size_px

__all__ = [
    "FillResult",
    "fill_frame",
    "needs_filling",
    "StarCSV",
    "read_star_csv",
    "write_filled_csv",
    "default_center",
    "common_star_indices",
    "PIXEL_ORIGIN_COMMENT",
]

PIXEL_ORIGIN_COMMENT = "# pixel origin 0: centre of the first pixel"


def default_center(size) -> tuple[float, float]:
    """The sensor centre ``((NX − 1)/2, (NY − 1)/2)`` in dzc pixels (origin 0)."""
    nx, ny = sensor_size_px(size)
    return ((nx - 1) / 2.0, (ny - 1) / 2.0)


# ---------------------------------------------------------------------------------------------
# filling
# ---------------------------------------------------------------------------------------------

@dataclass
class FillResult:
    """A frame's star list after filling.

    Attributes
    ----------
    ids : (M,) catalogue ids — the target's own stars first (in their order), then the filled.
    xy : (M, 2) pixel positions (origin 0).
    source : (M,) str — ``"observed"`` for the target's own stars, ``"filled"`` for predicted ones.
    contributors : (M,) int bit mask — 0 for observed stars; for a filled star bit k is set when
        neighbour k contributed (3 = the mean of neighbours 0 and 1).
    sigma_px : (M,) per-coordinate standard error of a filled position (px; NaN for observed
        stars, whose σ the caller knows) — for weighting filled stars in the plate solution.
    n_filled : number of filled stars.
    trajectories : per neighbour the fitted :class:`~dzc.trajectory.Trajectory` (paper's model),
        or None where it could not be fitted / was not used.
    check_rms_px : per neighbour the RMS length (px) of the prediction of the stars common with
        the target — for the paper's model the fit's rms; for the rigorous predictor an
        independent check (NaN without common stars).
    n_disagree : stars left out because the neighbours' predictions disagreed.
    notes : per neighbour a short text (why it was not used, or "ok").
    method : "paper" or "rigorous".
    """

    ids: np.ndarray
    xy: np.ndarray
    source: np.ndarray
    contributors: np.ndarray
    sigma_px: np.ndarray
    n_filled: int
    trajectories: list
    check_rms_px: list
    n_disagree: int = 0
    notes: list = field(default_factory=list)
    method: str = "paper"

    @property
    def filled(self) -> np.ndarray:
        """(M,) bool: True for the filled stars."""
        return self.contributors != 0


def _frame(d, what: str):
    """A frame dict's ids (N,) and xy (N, 2), checked (unique ids, matching lengths)."""
    if not isinstance(d, dict) or "ids" not in d or "xy" not in d:
        raise SolveError(f"{what} must be a dict with 'ids' and 'xy'")
    ids = np.asarray(d["ids"]).reshape(-1)
    xy = np.asarray(d["xy"], float)
    if xy.size == 0:
        xy = xy.reshape(0, 2)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) != len(ids):
        raise SolveError(f"{what}: xy must have shape ({len(ids)}, 2), got {xy.shape}")
    if len(np.unique(ids)) != len(ids):
        raise SolveError(f"{what}: catalogue ids are not unique")
    return ids, xy


def common_star_indices(ids_a, ids_b):
    """Indices (ia, ib) of the catalogue ids common to a and b (each without repeats):
    ``ids_a[ia] == ids_b[ib]``."""
    _, ia, ib = np.intersect1d(ids_a, ids_b, assume_unique=True, return_indices=True)
    return ia, ib


def _id_key(v):
    """A catalogue id as a dict key: a Python int or str rather than a numpy scalar."""
    return v.item() if hasattr(v, "item") else v


def _rigorous_inputs(target, neighbors, size, axis_itrs):
    """The neighbours' plates and the rotation axis (given, else from the first two plates)."""
    for k in ("rotation_deg", "t_mid"):
        if k not in target:
            raise SolveError(f"rigorous filling needs the target's {k!r}")
    plates = [nb.get("plate") for nb in neighbors]
    if axis_itrs is None:
        usable = [nb for nb in neighbors if nb.get("plate") is not None]
        if len(usable) < 2:
            raise SolveError("rigorous filling needs axis_itrs or two neighbours with plate solutions")
        axis_itrs, _ = axis_from_plates(usable[0]["plate"], usable[1]["plate"], size)
    return plates, np.asarray(axis_itrs, float)


def _clipped_shift(r: np.ndarray, k: float = 4.0):
    """Mean of the offsets r (N, 2) after iterative k·σ clipping of their lengths; returns the
    shift and the remaining residuals of the kept offsets."""
    keep = np.ones(len(r), bool)
    for _ in range(5):
        m = r[keep].mean(axis=0)
        d = np.linalg.norm(r - m, axis=1)
        sig = np.sqrt(np.mean(d[keep] ** 2)) if keep.sum() > 2 else np.inf
        new = d <= max(k * sig, 1e-9)
        if new.sum() < 2 or np.array_equal(new, keep):
            break
        keep = new
    m = r[keep].mean(axis=0)
    return m, r[keep] - m


class _FillInputs(NamedTuple):
    """The checked inputs of :func:`fill_frame`."""

    ids: np.ndarray           #: (N,) the target's catalogue ids
    xy: np.ndarray            #: (N, 2) its star positions (px)
    center: tuple             #: origin of the trajectory's centred coordinates (px)
    plates: list | None       #: per neighbour its plate solution or None (rigorous only)
    axis: np.ndarray | None   #: the instrument's rotation axis in ITRS (rigorous only)


class _Match(NamedTuple):
    """The stars of the target and of one neighbour: the common ones and the neighbour's
    stars the target lacks."""

    target_xy: np.ndarray     #: (N, 2) the target's stars (px)
    neighbor_xy: np.ndarray   #: (M, 2) the neighbour's stars (px)
    in_target: np.ndarray     #: indices into the target of the common stars
    in_neighbor: np.ndarray   #: indices into the neighbour of the same stars
    missing: np.ndarray       #: (M,) bool: the neighbour's stars missing from the target


class _Prediction(NamedTuple):
    """One neighbour's predictions of the stars the target lacks (``xy_px`` None: not used)."""

    trajectory: Trajectory | None   #: the paper's fitted trajectory (None: rigorous or not used)
    check_rms_px: float             #: RMS length of the prediction of the common stars (px)
    note: str                       #: "ok", "ok (shift …)" or why the neighbour was not used
    xy_px: np.ndarray | None = None     #: (K, 2) predicted positions of the missing stars
    sigma_px: np.ndarray | None = None  #: (K,) their per-coordinate σ (px)


class _Merged(NamedTuple):
    """The filled stars: the neighbours' predictions combined per star (lists, one per star)."""

    ids: list
    xy: list
    contributors: list        #: bit k set: neighbour k contributed
    sigma_px: list
    n_disagree: int           #: stars left out because the neighbours disagreed


def _fill_inputs(target, neighbors, size, center, method, axis_itrs) -> _FillInputs:
    """Check the arguments of :func:`fill_frame`; the centre defaults to the sensor centre and,
    for the rigorous predictor, the axis to that of the first two neighbours' plates."""
    if method not in ("paper", "rigorous"):
        raise SolveError(f"unknown filling method {method!r} (use 'paper' or 'rigorous')")
    t_ids, t_xy = _frame(target, "target")
    if center is None:
        center = default_center(size)
    sensor_size_px(size)
    if len(neighbors) == 0:
        raise SolveError("filling needs at least one neighbour frame")
    if len(neighbors) > 30:
        raise SolveError("at most 30 neighbour frames")
    plates, axis = _rigorous_inputs(target, neighbors, size, axis_itrs) if method == "rigorous" else (None, None)
    return _FillInputs(t_ids, t_xy, center, plates, axis)


def _paper_prediction(m: _Match, center, min_common: int, clip_sigma) -> _Prediction:
    """The paper's model: the trajectory (eqs. 7–8) fitted on the common stars carries the
    missing ones into the target."""
    if len(m.in_target) < min_common:
        return _Prediction(None, float("nan"), f"only {len(m.in_target)} stars in common (need {min_common})")
    traj = fit_trajectory(m.neighbor_xy[m.in_neighbor], m.target_xy[m.in_target], center, clip_sigma=clip_sigma)
    p = traj.predict(m.neighbor_xy[m.missing])
    s = traj.predict_sigma(m.neighbor_xy[m.missing])
    return _Prediction(traj, traj.rms_px, "ok", p, s)


def _shift_from_common(r: np.ndarray, min_common: int, rigorous_shift):
    """The mean offset (observed − predicted, 4σ-clipped) of the common stars' residuals ``r``
    and the residuals after it, when ``rigorous_shift`` asks for it (see :func:`fill_frame`);
    else ``(None, r)``."""
    if rigorous_shift and len(r) >= min_common:
        sh, r_sh = _clipped_shift(r)
        se = np.sqrt(np.mean(np.sum(r_sh ** 2, axis=1)) / max(len(r_sh) - 1, 1))
        if rigorous_shift != "auto" or np.hypot(*sh) > 3.0 * se:
            return sh, r_sh
    return None, r


def _rigorous_prediction(m: _Match, target, nb, plate, axis, *, min_common: int,
                         refraction_arcsec: float, rigorous_shift) -> _Prediction:
    """The rigorous predictor through the neighbour's plate, the encoder turn and the Earth's
    rotation (:func:`dzc.trajectory.rigorous_predict`), checked on (and, with
    ``rigorous_shift``, shifted to) the common stars."""
    if plate is None or "rotation_deg" not in nb or "t_mid" not in nb:
        return _Prediction(None, float("nan"), "no plate solution, rotation_deg or t_mid")
    args = (nb["rotation_deg"], target["rotation_deg"], nb["t_mid"], target["t_mid"], axis)
    p = rigorous_predict(plate, m.neighbor_xy[m.missing], *args, refraction_arcsec=refraction_arcsec)
    if not len(m.in_target):
        return _Prediction(None, float("nan"), "ok", p, np.full(len(p), np.nan))
    pc = rigorous_predict(plate, m.neighbor_xy[m.in_neighbor], *args, refraction_arcsec=refraction_arcsec)
    r = m.target_xy[m.in_target] - pc                              # observed − predicted
    shift, r = _shift_from_common(r, min_common, rigorous_shift)
    if shift is not None:
        p = p + shift
    check = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
    s = np.full(len(p), check / math.sqrt(2.0))
    note = "ok" if shift is None or not np.any(shift) else f"ok (shift {shift[0]:+.3f},{shift[1]:+.3f} px)"
    return _Prediction(None, check, note, p, s)


def _add_on_sensor(preds: dict, k: int, ids: np.ndarray, part: _Prediction, size, margin_px: float) -> None:
    """Add neighbour ``k``'s predictions that fall on the sensor (eq. 9) to ``preds``
    (id → list of (k, xy, σ))."""
    p, s = part.xy_px, part.sigma_px
    keep = on_sensor(p, size, margin_px) if len(p) else np.zeros(0, bool)   # eq. 9
    for i, xy_i, s_i in zip(ids[keep], p[keep], s[keep]):
        preds.setdefault(_id_key(i), []).append((k, xy_i, s_i))


def _check_neighbours_used(parts: list, method: str) -> None:
    """SolveError when no neighbour could be used."""
    notes = [p.note for p in parts]
    if all(p.trajectory is None for p in parts) and method == "paper":
        raise SolveError("no neighbour has enough stars in common with the frame to fit the "
                         f"trajectory ({'; '.join(notes)})")
    if method == "rigorous" and not any(n.startswith("ok") for n in notes):
        raise SolveError(f"no neighbour usable for rigorous filling ({'; '.join(notes)})")


def _merge_predictions(preds: dict, max_disagreement_px: float) -> _Merged:
    """Per star the mean of the neighbours' predictions (the paper), unless they disagree by
    more than ``max_disagreement_px``; σ of the mean from the predictions' σ."""
    f_ids, f_xy, f_src, f_sig = [], [], [], []
    n_disagree = 0
    for i in sorted(preds, key=lambda v: (str(type(v)), v)):
        lst = preds[i]
        pts = np.array([p for _, p, _ in lst])
        if len(pts) > 1:
            spread = np.max(np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2))
            if spread > max_disagreement_px:
                n_disagree += 1
                continue
        sig = np.array([s for _, _, s in lst], float)
        f_ids.append(i)
        f_xy.append(pts.mean(axis=0))                       # the paper's mean
        f_src.append(sum(1 << k for k, _, _ in lst))
        f_sig.append(float(np.sqrt(np.sum(sig ** 2))) / len(sig))
    return _Merged(f_ids, f_xy, f_src, f_sig, n_disagree)


def _fill_result(t_ids, t_xy, merged: _Merged, parts: list, method: str) -> FillResult:
    """The target's own stars followed by the filled ones."""
    nf = len(merged.ids)
    ids = np.concatenate([t_ids, np.asarray(merged.ids, dtype=t_ids.dtype)]) if nf else t_ids.copy()
    xy = np.vstack([t_xy, np.asarray(merged.xy).reshape(-1, 2)]) if nf else t_xy.copy()
    contributors = np.concatenate([np.zeros(len(t_ids), np.int64), np.asarray(merged.contributors, np.int64)])
    source = np.where(contributors != 0, "filled", "observed")
    sigma = np.concatenate([np.full(len(t_ids), np.nan), np.asarray(merged.sigma_px, float)])
    return FillResult(ids, xy, source, contributors, sigma, nf, [p.trajectory for p in parts],
                      [p.check_rms_px for p in parts], merged.n_disagree, [p.note for p in parts], method)


def fill_frame(target: dict, neighbors: list, size, center=None, *, method: str = "paper",
               min_common: int = 3, margin_px: float = 0.0, max_disagreement_px: float = 3.0,
               clip_sigma: float | None = 4.0, axis_itrs=None,
               refraction_arcsec: float = 0.0, rigorous_shift="auto") -> FillResult:
    """Fill the target frame's missing stars from its neighbours (paper 001, section 3).

    Parameters
    ----------
    target, neighbors : frames as dicts (see the module docstring).
    size : (NX, NY) sensor size in pixels (columns, rows).
    center : origin of the trajectory's centred coordinates (default the sensor centre); it
        changes only ``c1, c2``, not the predictions.
    method : "paper" — the 4-parameter trajectory (eqs. 7–9) fitted on the stars common to the
        target and each neighbour (at least ``min_common``); "rigorous" — through each
        neighbour's plate solution, encoder rotation and the Earth's rotation
        (:func:`dzc.trajectory.rigorous_predict`; needs no common stars).
    margin_px : keep only predictions at least this far inside the sensor (eq. 9).
    max_disagreement_px : stars whose neighbour predictions differ by more are left out.
    axis_itrs : rotation axis for "rigorous" (default: from the two neighbours' plates).
    refraction_arcsec : refraction constant R0 for "rigorous" (0: ignore its change).
    rigorous_shift : for "rigorous", when the target shares at least ``min_common`` stars with a
        neighbour, shift that neighbour's predictions by the mean offset (observed − predicted,
        4σ-clipped) of the common stars: it absorbs the instrument's small frame-to-frame tilt
        (axis wobble: a tilt δ moves the whole image by F·δ, 0.14 px for 0.4″ at F = 66 700 px),
        which the plates and encoder cannot see.  A shift, unlike a fitted similarity, cannot
        extrapolate badly from a small patch of surviving stars.  ``"auto"`` (default) applies
        it only when significant (|shift| > 3 × its standard error): without wobble the shift
        estimated from a few stars would only add its own noise to every filled star.

    Raises SolveError when no neighbour can be used.
    """
    inputs = _fill_inputs(target, neighbors, size, center, method, axis_itrs)
    parts: list[_Prediction] = []
    preds: dict = {}          # id -> list of (k, xy, sigma)
    for k, nb in enumerate(neighbors):
        n_ids, n_xy = _frame(nb, f"neighbour {k}")
        ia, ib = common_star_indices(inputs.ids, n_ids)
        match = _Match(inputs.xy, n_xy, ia, ib, ~np.isin(n_ids, inputs.ids))
        if method == "paper":
            part = _paper_prediction(match, inputs.center, min_common, clip_sigma)
        else:
            part = _rigorous_prediction(match, target, nb, inputs.plates[k], inputs.axis, min_common=min_common,
                                        refraction_arcsec=refraction_arcsec, rigorous_shift=rigorous_shift)
        parts.append(part)
        if part.xy_px is not None:
            _add_on_sensor(preds, k, n_ids[match.missing], part, size, margin_px)
    _check_neighbours_used(parts, method)
    return _fill_result(inputs.ids, inputs.xy, _merge_predictions(preds, max_disagreement_px), parts, method)


# ---------------------------------------------------------------------------------------------
# when does a frame need filling?
# ---------------------------------------------------------------------------------------------

class _Expected(NamedTuple):
    """The stars the neighbours predict on the target's sensor (through the paper's model)."""

    ids: np.ndarray           #: the predicted stars' ids, in the order the neighbours first show them
    xy: np.ndarray            #: (N, 2) their predicted positions (px), the mean over the neighbours that show them
    n_fitted: int             #: neighbours whose trajectory could be fitted
    best_common: int          #: the most stars the target shares with one neighbour


def _expected_stars(t_ids, t_xy, neighbors: list, size, center, min_common: int) -> _Expected:
    """Each neighbour's stars carried into the frame through the trajectory fitted on the
    common stars (at least ``min_common``); those that land on the sensor."""
    ids, xy = [], []
    n_fit = 0
    best_common = 0
    for k, nb in enumerate(neighbors):
        n_ids, n_xy = _frame(nb, f"neighbour {k}")
        ia, ib = common_star_indices(t_ids, n_ids)
        best_common = max(best_common, len(ia))
        if len(ia) < min_common:
            continue
        traj = fit_trajectory(n_xy[ib], t_xy[ia], center)
        p = traj.predict(n_xy)
        keep = on_sensor(p, size)
        n_fit += 1
        ids.append(n_ids[keep])
        xy.append(p[keep])
    if not ids:
        return _Expected(np.zeros(0, t_ids.dtype), np.zeros((0, 2)), n_fit, best_common)
    all_ids, all_xy = np.concatenate(ids), np.concatenate(xy)
    # one row per star (in the order first shown), its positions summed in the neighbours' order
    uniq, first, inv = np.unique(all_ids, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    row = rank[inv.reshape(-1)]
    total = np.zeros((uniq.size, 2))
    np.add.at(total, row, all_xy)
    count = np.bincount(row, minlength=uniq.size)
    return _Expected(uniq[order], total / count[:, None], n_fit, best_common)


def _clouded_over(t_ids, neighbors: list, nx: int, ny: int, best_common: int, min_common: int):
    """The verdict when no trajectory could be fitted: clouded over if the neighbours show
    enough stars, else undecided."""
    n_nb = max((len(np.asarray(nb["ids"]).reshape(-1)) for nb in neighbors), default=0)
    if n_nb >= min_common:
        region = {"x_min_px": 0.0, "x_max_px": float(nx - 1), "y_min_px": 0.0,
                  "y_max_px": float(ny - 1), "n_expected": int(n_nb),
                  "n_identified": int(len(t_ids)), "area_fraction": 1.0}
        return True, (f"only {best_common} stars in common with the neighbours "
                      f"(which show up to {n_nb}): the frame is clouded over"), region
    return False, "the neighbours have too few stars to judge", None


def _star_grids(e_xy, seen, nx: int, ny: int, stars_per_cell: float):
    """Expected and identified stars counted on a grid of about ``stars_per_cell`` expected
    stars per cell, square-ish cells: ``(expected (gy, gx), identified (gy, gx))``."""
    n_cells = max(4.0, len(e_xy) / stars_per_cell)
    gx = int(np.clip(round(math.sqrt(n_cells * nx / ny)), 2, 32))
    gy = int(np.clip(round(math.sqrt(n_cells * ny / nx)), 2, 32))
    cx = np.clip((e_xy[:, 0] / nx * gx).astype(int), 0, gx - 1)
    cy = np.clip((e_xy[:, 1] / ny * gy).astype(int), 0, gy - 1)
    exp_grid = np.zeros((gy, gx))
    seen_grid = np.zeros((gy, gx))
    np.add.at(exp_grid, (cy, cx), 1.0)
    np.add.at(seen_grid, (cy, cx), seen.astype(float))
    return exp_grid, seen_grid


def label_cells(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """The 4-connected regions of the True cells of a 2-D ``mask``: labels 1 … n in the raster
    order of each region's first cell, 0 elsewhere, and n -- what ``scipy.ndimage.label`` gives
    with its default structure, from :func:`scipy.sparse.csgraph.connected_components` (which the
    extraction has loaded already; scipy.ndimage costs a solve ~50 ms of import)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    mask = np.asarray(mask, bool)
    labels = np.zeros(mask.shape, np.int64)
    cells = np.flatnonzero(mask)                       # raster order
    if not len(cells):
        return labels, 0
    node = np.full(mask.size, -1, np.int64)
    node[cells] = np.arange(len(cells))
    grid = node.reshape(mask.shape)
    right = (grid[:, :-1] >= 0) & (grid[:, 1:] >= 0)
    down = (grid[:-1, :] >= 0) & (grid[1:, :] >= 0)
    a = np.r_[grid[:, :-1][right], grid[:-1, :][down]]
    b = np.r_[grid[:, 1:][right], grid[1:, :][down]]
    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(cells), len(cells)))
    n, comp = connected_components(g, directed=False)
    # connected_components numbers the components as it meets them in node order, i.e. in the
    # raster order of their first cell; made explicit here, since it is ndimage's numbering
    first = np.full(n, len(cells), np.int64)
    np.minimum.at(first, comp, np.arange(len(cells)))
    rank = np.empty(n, np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(n)
    labels.ravel()[cells] = rank[comp] + 1
    return labels, int(n)


def _empty_region(exp_grid, seen_grid, nx: int, ny: int, min_region_stars: int,
                  max_region_fraction: float) -> dict | None:
    """The largest connected region of cells (by expected stars) that expects at least
    ``min_region_stars`` stars of which at most ``max_region_fraction`` were identified."""
    gy, gx = exp_grid.shape
    deficient = seen_grid <= max_region_fraction * exp_grid      # includes cells expecting none
    labels, n_lab = label_cells(deficient)
    if not n_lab:
        return None
    idx = np.arange(1, n_lab + 1)
    e_sum = np.bincount(labels.ravel(), weights=exp_grid.ravel(), minlength=n_lab + 1)[1:]
    s_sum = np.bincount(labels.ravel(), weights=seen_grid.ravel(), minlength=n_lab + 1)[1:]
    ok = (e_sum >= min_region_stars) & (s_sum <= max_region_fraction * e_sum)
    if not np.any(ok):
        return None
    best = idx[ok][np.argmax(e_sum[ok])]
    rows, cols = np.nonzero(labels == best)
    return {"x_min_px": float(cols.min() * nx / gx), "x_max_px": float((cols.max() + 1) * nx / gx - 1),
            "y_min_px": float(rows.min() * ny / gy), "y_max_px": float((rows.max() + 1) * ny / gy - 1),
            "n_expected": int(e_sum[best - 1]), "n_identified": int(s_sum[best - 1]),
            "area_fraction": float(len(rows) / (gx * gy))}


def needs_filling(target_ids, target_xy, neighbors: list, size, center=None, *,
                  min_fraction: float = 0.75, min_region_stars: int = 8,
                  max_region_fraction: float = 0.25, min_common: int = 3,
                  stars_per_cell: float = 4.0):
    """Decide whether a frame needs filling, from its neighbours' prediction.

    Each neighbour's stars are carried into the frame through the trajectory fitted on the stars
    common to both (the paper's model); those that land on the sensor are the stars the frame is
    expected to show.

    The frame needs filling when

    1. fewer than ``min_fraction`` of the expected stars were identified in it, or
    2. a connected region of the sensor (cells of a grid with ~``stars_per_cell`` expected stars
       each) holds at least ``min_region_stars`` expected stars of which at most
       ``max_region_fraction`` were identified — a cloud, or
    3. it has fewer than ``min_common`` stars in common with every neighbour (the trajectory
       cannot even be fitted: a frame clouded over).

    Returns ``(needed: bool, reason: str, empty_region: dict | None)``; ``empty_region`` has
    ``x_min_px, x_max_px, y_min_px, y_max_px`` (bounding box of the region's cells, origin 0),
    ``n_expected``, ``n_identified`` and ``area_fraction`` (of the sensor).
    """
    t_ids, t_xy = _frame({"ids": target_ids, "xy": target_xy}, "target")
    nx, ny = sensor_size_px(size)
    if center is None:
        center = default_center(size)
    expected = _expected_stars(t_ids, t_xy, neighbors, size, center, min_common)
    if expected.n_fitted == 0:
        return _clouded_over(t_ids, neighbors, nx, ny, expected.best_common, min_common)
    e_ids, e_xy = expected.ids, expected.xy
    seen = np.isin(e_ids, t_ids)
    n_exp = len(e_ids)
    n_seen = int(seen.sum())
    frac = n_seen / n_exp if n_exp else 1.0
    exp_grid, seen_grid = _star_grids(e_xy, seen, nx, ny, stars_per_cell)
    region = _empty_region(exp_grid, seen_grid, nx, ny, min_region_stars, max_region_fraction)
    cloud = "" if region is None else (
        f"a region of {100 * region['area_fraction']:.0f}% of the sensor shows "
        f"{region['n_identified']} of the {region['n_expected']} stars the neighbours predict "
        "there (cloud)")
    if frac < min_fraction:
        return True, (f"only {n_seen} of the {n_exp} stars the neighbours predict were "
                      f"identified ({100 * frac:.0f}%)" + (f"; {cloud}" if cloud else "")), region
    if region is not None:
        return True, cloud, region
    return False, f"{n_seen} of the {n_exp} predicted stars identified ({100 * frac:.0f}%)", None


# ---------------------------------------------------------------------------------------------
# CSV star lists
# ---------------------------------------------------------------------------------------------

@dataclass
class StarCSV:
    """A star-list CSV: ``columns`` (header names), ``rows`` (list of lists of str, as read),
    ``ids`` (int64 when all ids are integers, else str), ``xy`` (N, 2) px, ``comments``."""

    path: str
    columns: list
    rows: list
    ids: np.ndarray
    xy: np.ndarray
    comments: list

    def column(self, name: str) -> np.ndarray:
        """A numeric column as float (NaN where empty); KeyError if absent."""
        j = self.columns.index(name)
        out = np.full(len(self.rows), np.nan)
        for i, r in enumerate(self.rows):
            v = r[j].strip() if j < len(r) else ""
            if v:
                try:
                    out[i] = float(v)
                except ValueError:
                    raise FrameError(f"column {name!r}: {v!r} is not a number "
                                     f"(row {i + 1} of the data)", path=self.path) from None
        return out

    def as_frame(self) -> dict:
        return {"ids": self.ids, "xy": self.xy}


def read_star_csv(path, required=("catalog_id", "x", "y")) -> StarCSV:
    """Read a star-list CSV (catalog_id, x, y in pixels with origin 0; extra columns kept).

    Lines starting with ``#`` are comments; the first other line is the header.  Raises
    :class:`~dzc.errors.FrameError` naming the file and line for: a missing file, no header, a
    missing required column, a short row, a non-numeric or non-finite x/y, an empty or
    duplicated catalog_id, or no stars.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise FrameError("no such star-list file", path=p) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FrameError(f"cannot read the star list: {exc}", path=p) from None
    comments, header, rows, lines = [], None, [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            comments.append(s)
            continue
        rec = next(csv.reader([line]))
        if header is None:
            header = [h.strip() for h in rec]
            missing = [c for c in required if c not in header]
            if missing:
                raise FrameError(f"line {lineno}: the header lacks column(s) {', '.join(missing)} "
                                 f"(has {', '.join(header)})", path=p)
            continue
        if len(rec) < len(header):
            raise FrameError(f"line {lineno}: {len(rec)} fields, the header has {len(header)}", path=p)
        rows.append(rec)
        lines.append(lineno)
    if header is None:
        raise FrameError("no header line (expected catalog_id,x,y,...)", path=p)
    if not rows:
        raise FrameError("no stars in the star list", path=p)
    jid, jx, jy = (header.index(c) for c in required[:3])
    ids_s, xy = [], np.empty((len(rows), 2))
    for i, (rec, ln) in enumerate(zip(rows, lines)):
        cid = rec[jid].strip()
        if not cid:
            raise FrameError(f"line {ln}: empty catalog_id", path=p)
        ids_s.append(cid)
        for col, j in ((0, jx), (1, jy)):
            try:
                v = float(rec[j])
            except ValueError:
                raise FrameError(f"line {ln}: {header[j]} = {rec[j].strip()!r} is not a number", path=p) from None
            if not math.isfinite(v):
                raise FrameError(f"line {ln}: {header[j]} is not finite", path=p)
            xy[i, col] = v
    try:
        ids = np.array([int(v) for v in ids_s], dtype=np.int64)
    except ValueError:
        ids = np.array(ids_s, dtype=str)
    uniq, first, counts = np.unique(ids, return_index=True, return_counts=True)
    if np.any(counts > 1):
        dup = uniq[counts > 1][0]
        lns = [lines[i] for i in np.flatnonzero(ids == dup)]
        raise FrameError(f"line {lns[1]}: catalog_id {dup} appears again (first on line {lns[0]})", path=p)
    return StarCSV(str(p), header, rows, ids, xy, comments)


def _lon_shift_deg(tcsv: StarCSV, ncsv: StarCSV):
    """Median change of the stars' terrestrial longitude from the neighbour to the target (deg),
    from the stars common to both; None without lon_deg columns or common stars."""
    if "lon_deg" not in tcsv.columns or "lon_deg" not in ncsv.columns:
        return None
    ia, ib = common_star_indices(tcsv.ids, ncsv.ids)
    if len(ia) == 0:
        return None
    d = tcsv.column("lon_deg")[ia] - ncsv.column("lon_deg")[ib]
    d = wrap_deg(d)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if len(d) else None


def write_filled_csv(path, target: StarCSV, neighbors: list, result: FillResult,
                     extra_comments=()) -> None:
    """Write the filled star list atomically: the target's columns (rows as read) plus a
    ``filled`` column (0/1); filled rows have catalog_id, x, y and — where target and neighbours
    have them — lon_deg, lat_deg carried from the neighbour(s), the longitude shifted by the
    median longitude change of the common stars (the Earth's rotation between the epochs;
    good to ~0.2″, refraction changes neglected); other columns are left empty."""
    cols = [c for c in target.columns if c != "filled"]
    jt = {c: target.columns.index(c) for c in cols}
    n_t = len(target.rows)
    # per neighbour: id -> row index, lon shift
    nb_index = [{_id_key(v): i for i, v in enumerate(nb.ids)} for nb in neighbors]
    shifts = [_lon_shift_deg(target, nb) for nb in neighbors]
    nb_lon = [nb.column("lon_deg") if "lon_deg" in nb.columns else None for nb in neighbors]
    nb_lat = [nb.column("lat_deg") if "lat_deg" in nb.columns else None for nb in neighbors]
    out_rows = []
    for r in target.rows:
        row = [r[jt[c]] if jt[c] < len(r) else "" for c in cols]
        out_rows.append(row + ["0"])
    for j in range(n_t, len(result.ids)):
        cid = _id_key(result.ids[j])
        vals = {c: "" for c in cols}
        vals["catalog_id"] = str(cid)
        vals["x"] = f"{result.xy[j, 0]:.3f}"
        vals["y"] = f"{result.xy[j, 1]:.3f}"
        lons, lats = [], []
        for k in range(len(neighbors)):
            if not (int(result.contributors[j]) >> k) & 1:
                continue
            i = nb_index[k].get(cid)
            if i is None or shifts[k] is None or nb_lon[k] is None:
                continue
            lons.append(nb_lon[k][i] + shifts[k])
            if nb_lat[k] is not None:
                lats.append(nb_lat[k][i])
        if lons and "lon_deg" in vals:
            z = np.mean(np.exp(1j * np.radians(lons)))
            vals["lon_deg"] = f"{np.degrees(np.angle(z)):.7f}"   # east-positive, (-180, 180]
        if lats and "lat_deg" in vals:
            vals["lat_deg"] = f"{np.mean(lats):.7f}"
        out_rows.append([vals[c] for c in cols] + ["1"])
    p = Path(path)
    comments = [PIXEL_ORIGIN_COMMENT] + [c for c in target.comments if c != PIXEL_ORIGIN_COMMENT]
    comments += [c if c.startswith("#") else f"# {c}" for c in extra_comments]
    from ._io import atomic_open

    try:
        with atomic_open(p, "w", newline="", encoding="utf-8") as fh:
            for c in comments:
                fh.write(c + "\n")
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(cols + ["filled"])
            w.writerows(out_rows)
    except OSError as exc:
        raise FrameError(f"cannot write the output: {exc.strerror or exc}", path=p) from None
