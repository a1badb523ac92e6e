"""WGS84 <-> UTM (EPSG:326zz / 327zz) with Krüger's series, as nuPlan's map loader needs.

nuPlan's map.gpkg layers are stored in WGS84 longitude/latitude; nuplan-devkit reprojects every layer into the
UTM zone its `meta` table names (`projectedCoordSystem`, e.g. epsg:32611 for Las Vegas), which is the frame the
logs' ego poses are in. pyproj is not a dependency of this project, so the projection is written out here:
Krüger's n-series to third order (Karney 2011 / the USGS UTM definition), accurate to well under a millimetre
within a UTM zone. Tests check it against pyproj's output.
"""

from __future__ import annotations

import numpy as np

_A = 6378137.0  # WGS84 semi-major axis
_F = 1.0 / 298.257223563
_N = _F / (2.0 - _F)
_K0 = 0.9996
_E0 = 500000.0
_N0_SOUTH = 10000000.0
_RECT = _A / (1.0 + _N) * (1.0 + _N**2 / 4.0 + _N**4 / 64.0)  # rectifying radius
_ALPHA = (_N / 2 - 2 * _N**2 / 3 + 5 * _N**3 / 16, 13 * _N**2 / 48 - 3 * _N**3 / 5, 61 * _N**3 / 240)
_BETA = (_N / 2 - 2 * _N**2 / 3 + 37 * _N**3 / 96, _N**2 / 48 + _N**3 / 15, 17 * _N**3 / 480)
_DELTA = (2 * _N - 2 * _N**2 / 3 - 2 * _N**3, 7 * _N**2 / 3 - 8 * _N**3 / 5, 56 * _N**3 / 15)
_E2N = 2.0 * np.sqrt(_N) / (1.0 + _N)  # first eccentricity


def utm_zone_of_epsg(code: int) -> tuple[int, bool]:
    """EPSG:326zz -> (zz, north), EPSG:327zz -> (zz, south). Raises ValueError for anything else."""
    if 32601 <= code <= 32660:
        return code - 32600, False
    if 32701 <= code <= 32760:
        return code - 32700, True
    raise ValueError(f"EPSG:{code} is not a WGS84 UTM zone")


def _central_meridian(zone: int) -> float:
    return np.radians(6.0 * zone - 183.0)


def lonlat_to_utm(lon: np.ndarray, lat: np.ndarray, zone: int, south: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Degrees -> (easting, northing) metres."""
    phi = np.radians(np.asarray(lat, np.float64))
    dlam = np.radians(np.asarray(lon, np.float64)) - _central_meridian(zone)
    sin_phi = np.sin(phi)
    t = np.sinh(np.arctanh(sin_phi) - _E2N * np.arctanh(_E2N * sin_phi))
    xi = np.arctan2(t, np.cos(dlam))
    eta = np.arctanh(np.sin(dlam) / np.sqrt(1.0 + t * t))
    e, n = eta.copy(), xi.copy()
    for j, a in enumerate(_ALPHA, start=1):
        e += a * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
        n += a * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
    return _E0 + _K0 * _RECT * e, (_N0_SOUTH if south else 0.0) + _K0 * _RECT * n


def utm_to_lonlat(easting: np.ndarray, northing: np.ndarray, zone: int,
                  south: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(easting, northing) metres -> (lon, lat) degrees; the inverse of lonlat_to_utm."""
    xi = (np.asarray(northing, np.float64) - (_N0_SOUTH if south else 0.0)) / (_K0 * _RECT)
    eta = (np.asarray(easting, np.float64) - _E0) / (_K0 * _RECT)
    xi_p, eta_p = xi.copy(), eta.copy()
    for j, b in enumerate(_BETA, start=1):
        xi_p -= b * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
        eta_p -= b * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
    chi = np.arcsin(np.sin(xi_p) / np.cosh(eta_p))
    phi = chi.copy()
    for j, d in enumerate(_DELTA, start=1):
        phi += d * np.sin(2 * j * chi)
    lam = _central_meridian(zone) + np.arctan2(np.sinh(eta_p), np.cos(xi_p))
    return np.degrees(lam), np.degrees(phi)
