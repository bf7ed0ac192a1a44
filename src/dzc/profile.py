"""Astrogeodetic levelling along a profile of stations (``dzc profile``, docs/profile.md).

The geoid height difference between two stations A and B follows from the deflections of the
vertical along the line joining them (Heiskanen & Moritz 1967, *Physical Geodesy*, §5-14;
Torge & Müller 2012, *Geodesy*, 4th ed., §6.7.1 "astrogeodetic levelling"; for the modern use
with digital zenith cameras: Hirt & Flury 2008, J. Geodesy 82:231-248):

    N(B) - N(A) = -∫_A^B ε ds,        ε = ξ cos α + η sin α

with ε the component of the deflection along the line (rad), α the azimuth of the line (from
north through east), s the arc length (m).  Sign: ξ = Φ - φ > 0 means the plumb line points
further north than the ellipsoid normal, i.e. the geoid falls towards the north; a geoid that
rises towards the north has ξ < 0 along a northward profile and ΔN > 0.

Between consecutive stations the integral is taken by the trapezoidal rule on the WGS84
geodesic (geographiclib: distance ``s12`` and the azimuths ``azi1`` at A and ``azi2`` at B):

    ΔN = -(ε_A + ε_B)/2 · s,   ε_A = ξ_A cos azi1 + η_A sin azi1,   ε_B = ξ_B cos azi2 + η_B sin azi2

Each station's deflection is projected onto the direction of the geodesic *at that station*
(azi2 is the forward azimuth of the geodesic at B, so no reversal by 180° is needed).

Uncertainty (stations independent, ξ and η of a station independent): N_k is linear in all the
stations' ξ_i and η_i, N_k = -Σ_i (a_ki ξ_i + b_ki η_i), with

    a_ki = [1 ≤ i ≤ k] · s_i/2 · cos azi2_i  +  [i+1 ≤ k] · s_{i+1}/2 · cos azi1_{i+1}
    b_ki = the same with sin

(segment i runs from station i-1 to station i).  Hence σ²(N_k) = Σ_i a_ki² σ_ξi² + b_ki² σ_ηi².
A station shared by two segments enters both with its *one* ξ, η: its coefficients are added
before squaring, which is not the same as adding the segments' σ's in quadrature (that would
drop the correlation between consecutive segments and underestimate σ by up to √2).

Units: latitudes, longitudes and azimuths in degrees; ξ, η and their σ in arcseconds; distances
and geoid heights in metres.
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from ._io import atomic_path, atomic_write_text, os_error_reason
from .errors import DzcError

ARCSEC_RAD = math.pi / (180.0 * 3600.0)
#: two consecutive stations closer than this (m) are refused
MIN_SEGMENT_M = 1.0

REQUIRED_COLUMNS = ("station", "latitude_deg", "longitude_deg", "xi_arcsec", "eta_arcsec",
                    "sigma_xi_arcsec", "sigma_eta_arcsec")
MODEL_COLUMNS = ("model_xi_arcsec", "model_eta_arcsec")
OUTPUT_COLUMNS = ("station", "distance_m", "azimuth_deg", "dN_m", "N_m", "sigma_N_m", "model_N_m")


class ProfileError(DzcError):
    """A station list cannot be read or levelled."""


@dataclass
class ProfileStation:
    """One station of the profile: geodetic position (deg), deflection ξ, η and σ's (arcsec),
    optionally a model's deflection (arcsec).  ``row`` is its line in the input (for messages)."""

    station: str
    latitude_deg: float
    longitude_deg: float
    xi_arcsec: float
    eta_arcsec: float
    sigma_xi_arcsec: float
    sigma_eta_arcsec: float
    model_xi_arcsec: float | None = None
    model_eta_arcsec: float | None = None
    row: int | None = None


@dataclass
class ProfilePoint:
    """One station of the levelled profile.

    ``distance_m``: cumulative geodesic distance from the first station; ``azimuth_deg``: the
    azimuth of the segment arriving at the station (mean of azi1 and azi2, deg; None for the
    first); ``dN_m``: N difference over that segment (None for the first); ``N_m``: geoid height
    relative to the first station (0 there); ``sigma_N_m``: its σ; ``model_N_m``: the same
    levelling with the model deflections (None without them)."""

    station: str
    distance_m: float
    azimuth_deg: float | None
    dN_m: float | None
    N_m: float
    sigma_N_m: float
    model_N_m: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


# ------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------
def _number(text, column: str, where: str, path) -> float:
    try:
        v = float(str(text).strip())
    except (TypeError, ValueError):
        raise ProfileError(f"{where}: {column} is not a number ({text!r})", path) from None
    if not math.isfinite(v):
        raise ProfileError(f"{where}: {column} is not finite ({text!r})", path)
    return v


def _station_from_row(row: dict, line: int, has_model: bool, path) -> ProfileStation:
    name = (row.get("station") or "").strip()
    where = f"row {line}" + (f" (station {name})" if name else "")
    if not name:
        raise ProfileError(f"{where}: empty station name", path)
    v = {c: _number(row.get(c), c, where, path) for c in REQUIRED_COLUMNS[1:]}
    if has_model:
        v.update({c: _number(row.get(c), c, where, path) for c in MODEL_COLUMNS})
    if abs(v["latitude_deg"]) > 90.0:
        raise ProfileError(f"{where}: latitude_deg {v['latitude_deg']:g} is outside [-90, 90]", path)
    for c in ("sigma_xi_arcsec", "sigma_eta_arcsec"):
        if v[c] < 0:
            raise ProfileError(f"{where}: {c} is negative ({v[c]:g})", path)
    return ProfileStation(station=name, row=line, **v)


def read_stations_csv(path: str | os.PathLike) -> list[ProfileStation]:
    """Read a station list (CSV with a header; columns :data:`REQUIRED_COLUMNS`, optionally
    :data:`MODEL_COLUMNS`; extra columns ignored; lines starting with ``#`` are comments).
    The order of the rows is the order of the profile.  Raises :class:`ProfileError` with one
    line naming the file and the row."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            lines = [(i, ln) for i, ln in enumerate(fh, 1) if ln.strip() and not ln.lstrip().startswith("#")]
    except OSError as exc:
        raise ProfileError(f"cannot read ({os_error_reason(exc)})", path) from None
    except UnicodeDecodeError:
        raise ProfileError("not a text (UTF-8) CSV file", path) from None
    if not lines:
        raise ProfileError("empty: expected a CSV header with " + ", ".join(REQUIRED_COLUMNS), path)
    reader = csv.DictReader([ln for _, ln in lines])
    header = [h.strip() for h in (reader.fieldnames or [])]
    reader.fieldnames = header
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise ProfileError(f"missing column(s) {', '.join(missing)} (header: {','.join(header)})", path)
    model = [c for c in MODEL_COLUMNS if c in header]
    if len(model) == 1:
        raise ProfileError(f"{model[0]} without {(set(MODEL_COLUMNS) - set(model)).pop()}: give both or neither", path)
    stations = [_station_from_row(row, lines[k + 1][0], bool(model), path) for k, row in enumerate(reader)]
    check_stations(stations, path)
    return stations


def check_stations(stations: list[ProfileStation], path=None) -> None:
    """Refuse fewer than 2 stations and consecutive stations closer than :data:`MIN_SEGMENT_M`."""
    if len(stations) < 2:
        raise ProfileError(f"{len(stations)} station(s): a profile needs at least 2", path)
    for a, b in zip(stations, stations[1:]):
        s_m = _inverse(a, b)["s12"]
        if s_m < MIN_SEGMENT_M:
            where = f"row {b.row} (station {b.station})" if b.row is not None else f"station {b.station}"
            raise ProfileError(f"{where} is {s_m:.3f} m from the previous station {a.station}: two "
                               f"consecutive stations at the same place (< {MIN_SEGMENT_M:g} m)", path)


# ------------------------------------------------------------------------------------------
# levelling
# ------------------------------------------------------------------------------------------
def _inverse(a: ProfileStation, b: ProfileStation) -> dict:
    from geographiclib.geodesic import Geodesic

    return Geodesic.WGS84.Inverse(a.latitude_deg, a.longitude_deg, b.latitude_deg, b.longitude_deg)


def _mean_azimuth_deg(azi1_deg: float, azi2_deg: float) -> float:
    """Circular mean of two azimuths, in [0, 360)."""
    x = math.cos(math.radians(azi1_deg)) + math.cos(math.radians(azi2_deg))
    y = math.sin(math.radians(azi1_deg)) + math.sin(math.radians(azi2_deg))
    return math.degrees(math.atan2(y, x)) % 360.0


def segment_geometry(stations: list[ProfileStation]) -> list[tuple[float, float, float]]:
    """Per segment (station i-1 → i): (s_m, azi1_deg at i-1, azi2_deg at i), WGS84 geodesic."""
    out = []
    for a, b in zip(stations, stations[1:]):
        g = _inverse(a, b)
        out.append((g["s12"], g["azi1"], g["azi2"]))
    return out


def _levelled_N_m(xi_arcsec, eta_arcsec, geometry) -> tuple[list[float], list[float]]:
    """Trapezoidal levelling: (dN_m per segment, cumulative N_m per station with N_0 = 0)."""
    dn_m, n_m = [], [0.0]
    for i, (s_m, azi1, azi2) in enumerate(geometry):
        eps_a = xi_arcsec[i] * math.cos(math.radians(azi1)) + eta_arcsec[i] * math.sin(math.radians(azi1))
        eps_b = xi_arcsec[i + 1] * math.cos(math.radians(azi2)) + eta_arcsec[i + 1] * math.sin(math.radians(azi2))
        d = -0.5 * (eps_a + eps_b) * ARCSEC_RAD * s_m
        dn_m.append(d)
        n_m.append(n_m[-1] + d)
    return dn_m, n_m


def coefficients_m_per_rad(geometry, k: int) -> list[tuple[float, float]]:
    """(a_ki, b_ki) of N_k = -Σ_i (a_ki ξ_i + b_ki η_i), ξ, η in rad, per station i (m/rad):
    each station's two segment contributions added (module docstring)."""
    coef = [[0.0, 0.0] for _ in range(len(geometry) + 1)]
    for j, (s_m, azi1, azi2) in enumerate(geometry[:k]):       # segment j: station j -> j+1
        for i, azi in ((j, azi1), (j + 1, azi2)):
            coef[i][0] += 0.5 * s_m * math.cos(math.radians(azi))
            coef[i][1] += 0.5 * s_m * math.sin(math.radians(azi))
    return [tuple(c) for c in coef]


def sigma_N_m(stations: list[ProfileStation], geometry) -> list[float]:
    """σ of N_k (m) for every station k: σ² = Σ_i a_ki² σ_ξi² + b_ki² σ_ηi² (independent stations)."""
    out = []
    for k in range(len(stations)):
        var = 0.0
        for st, (a, b) in zip(stations, coefficients_m_per_rad(geometry, k)):
            var += (a * st.sigma_xi_arcsec * ARCSEC_RAD) ** 2 + (b * st.sigma_eta_arcsec * ARCSEC_RAD) ** 2
        out.append(math.sqrt(var))
    return out


def level(stations: list[ProfileStation]) -> list[ProfilePoint]:
    """Astrogeodetic levelling along ``stations`` in the given order (module docstring):
    N relative to the first station (m), its σ (m), and the model's N if every station has
    model deflections.  Raises :class:`ProfileError` for < 2 stations or coincident
    consecutive stations."""
    check_stations(stations)
    geometry = segment_geometry(stations)
    dn_m, n_m = _levelled_N_m([s.xi_arcsec for s in stations], [s.eta_arcsec for s in stations], geometry)
    has_model = all(s.model_xi_arcsec is not None and s.model_eta_arcsec is not None for s in stations)
    model_n_m = (_levelled_N_m([s.model_xi_arcsec for s in stations], [s.model_eta_arcsec for s in stations],
                               geometry)[1] if has_model else [None] * len(stations))
    sig_m = sigma_N_m(stations, geometry)
    points, dist_m = [], 0.0
    for k, st in enumerate(stations):
        azi = None
        if k > 0:
            s_m, azi1, azi2 = geometry[k - 1]
            dist_m += s_m
            azi = _mean_azimuth_deg(azi1, azi2)
        points.append(ProfilePoint(station=st.station, distance_m=dist_m, azimuth_deg=azi,
                                   dN_m=dn_m[k - 1] if k > 0 else None, N_m=n_m[k], sigma_N_m=sig_m[k],
                                   model_N_m=model_n_m[k]))
    return points


# ------------------------------------------------------------------------------------------
# output
# ------------------------------------------------------------------------------------------
def _cell(v, fmt: str) -> str:
    return "" if v is None else format(v, fmt)


def profile_csv_text(points: list[ProfilePoint]) -> str:
    """The profile as CSV text with the columns :data:`OUTPUT_COLUMNS` (empty cells for None)."""
    rows = [",".join(OUTPUT_COLUMNS)]
    for p in points:
        name = p.station if not any(c in p.station for c in ',"\n') else '"' + p.station.replace('"', '""') + '"'
        rows.append(",".join([name, _cell(p.distance_m, ".4f"), _cell(p.azimuth_deg, ".8f"), _cell(p.dN_m, ".6f"),
                              _cell(p.N_m, ".6f"), _cell(p.sigma_N_m, ".6f"), _cell(p.model_N_m, ".6f")]))
    return "\n".join(rows) + "\n"


def write_profile_csv(points: list[ProfilePoint], path: str | os.PathLike) -> Path:
    """Write the profile (:func:`profile_csv_text`) to ``path`` atomically."""
    return atomic_write_text(path, profile_csv_text(points))


def plot_profile(points: list[ProfilePoint], path: str | os.PathLike) -> Path:
    """PNG of N (m) with its ±σ band against the distance along the profile (km), station
    labels, and the model's N if present.  Agg canvas, no pyplot state; written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    d_km = [p.distance_m / 1000.0 for p in points]
    n = [p.N_m for p in points]
    sig = [p.sigma_N_m for p in points]
    fig = Figure(figsize=(8, 4.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.fill_between(d_km, [a - b for a, b in zip(n, sig)], [a + b for a, b in zip(n, sig)],
                    color="tab:blue", alpha=0.2, label="±1σ")
    ax.plot(d_km, n, "o-", color="tab:blue", label="astrogeodetic N")
    if all(p.model_N_m is not None for p in points):
        ax.plot(d_km, [p.model_N_m for p in points], "s--", color="tab:orange", label="model N")
    for x, y, p in zip(d_km, n, points):
        ax.annotate(p.station, (x, y), textcoords="offset points", xytext=(0, 6), ha="center", fontsize=8)
    ax.set_xlabel("distance along the profile (km)")
    ax.set_ylabel(f"N − N({points[0].station}) (m)")
    ax.set_title("Astrogeodetic levelling")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)


# ------------------------------------------------------------------------------------------
# stations from the batch database
# ------------------------------------------------------------------------------------------
def _weighted_mean(values_sigmas) -> tuple[float, float]:
    w = [1.0 / s ** 2 for _, s in values_sigmas]
    return sum(v * wi for (v, _), wi in zip(values_sigmas, w)) / sum(w), 1.0 / math.sqrt(sum(w))


def _usable(r: dict) -> bool:
    keys = ("xi_arcsec", "eta_arcsec", "sigma_latitude_arcsec", "sigma_longitude_arcsec",
            "geodetic_latitude_deg", "geodetic_longitude_deg")
    return (r.get("status") == "ok" and all(r.get(k) is not None for k in keys)
            and r["sigma_latitude_arcsec"] > 0 and r["sigma_longitude_arcsec"] > 0)


def stations_from_db(db_path: str | os.PathLike, names: list[str]) -> list[ProfileStation]:
    """The named stations, in the given order, from a station database (``dzc batch``): per
    station the σ-weighted mean (w = 1/σ²) of its latest ok sessions' ξ (σ of latitude) and η
    (σ of longitude, an arc), σ = 1/√Σw; position: mean of those sessions' geodetic φ, λ.
    Refuses unknown names and stations without a usable ok session, in one line."""
    from .db import StationDB

    with StationDB(db_path, create=False) as db:
        rows = db.sessions(latest=True)
    known = {r["station"] for r in rows if r.get("station") is not None}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ProfileError(f"unknown station(s) {', '.join(unknown)} (the database has {len(known)} station(s))", db_path)
    out = []
    for name in names:
        ok = [r for r in rows if r["station"] == name and _usable(r)]
        if not ok:
            raise ProfileError(f"station {name} has no ok session with ξ, η and their σ's", db_path)
        xi, s_xi = _weighted_mean([(r["xi_arcsec"], r["sigma_latitude_arcsec"]) for r in ok])
        eta, s_eta = _weighted_mean([(r["eta_arcsec"], r["sigma_longitude_arcsec"]) for r in ok])
        lat = sum(r["geodetic_latitude_deg"] for r in ok) / len(ok)
        lon = sum(r["geodetic_longitude_deg"] for r in ok) / len(ok)
        out.append(ProfileStation(name, lat, lon, xi, eta, s_xi, s_eta))
    check_stations(out, db_path)
    return out
