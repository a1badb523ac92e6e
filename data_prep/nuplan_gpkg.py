"""Read GeoPackage feature tables with the standard library's sqlite3 and shapely.

A GeoPackage geometry blob is a small binary header ("GP", version, flags, srs id, optional envelope) followed
by ordinary WKB (GeoPackage 1.3, §2.1.3). We strip the header and hand the WKB to shapely's vectorised reader.
"""

from __future__ import annotations

import sqlite3
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from pipeline.errors import DataError

_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}


def gpkg_wkb(blob: bytes) -> bytes | None:
    """The WKB inside a GeoPackage geometry blob; None for an empty geometry. Raises ValueError if malformed."""
    if len(blob) < 8 or blob[:2] != b"GP":
        raise ValueError("not a GeoPackage geometry (no 'GP' magic)")
    flags = blob[3]
    if flags & 0x20:
        raise ValueError("extended GeoPackage geometry types are not supported")
    envelope = (flags >> 1) & 0x07
    if envelope not in _ENVELOPE_BYTES:
        raise ValueError(f"invalid envelope indicator {envelope}")
    if flags & 0x10:
        return None
    start = 8 + _ENVELOPE_BYTES[envelope]
    if len(blob) <= start:
        raise ValueError("geometry blob ends inside its header")
    return bytes(blob[start:])


@dataclass
class FeatureTable:
    """One layer: attribute columns (the primary key under "fid") and its geometries, all row-aligned."""

    columns: dict[str, list]
    geometry: np.ndarray  # (rows,) shapely geometries, None where empty
    srs_id: int

    def __len__(self) -> int:
        return len(self.geometry)


def _quoted(identifier: str) -> str:
    return '"' + identifier.replace('"', '""') + '"'


def _read_only(path: Path) -> str:
    return f"file:{path}?mode=ro"


def _open(path: str | Path) -> sqlite3.Connection:
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "map.gpkg", "a nuPlan GeoPackage map file", reason="navsim: map file missing")
    try:
        conn = sqlite3.connect(_read_only(path), uri=True)
        conn.execute("SELECT count(*) FROM gpkg_contents").fetchone()
    except sqlite3.DatabaseError as e:
        raise DataError(path, "gpkg_contents", f"a GeoPackage (SQLite) database ({e})",
                        reason="navsim: corrupt map file") from None
    return conn


def srs_epsg(conn: sqlite3.Connection, srs_id: int, path: Path) -> int:
    """The EPSG code of a GeoPackage spatial reference system id."""
    row = conn.execute(
        "SELECT organization, organization_coordsys_id FROM gpkg_spatial_ref_sys WHERE srs_id = ?", (srs_id,)
    ).fetchone()
    if row is None or str(row[0]).upper() != "EPSG":
        raise DataError(path, f"gpkg_spatial_ref_sys[{srs_id}]", "an EPSG coordinate reference system",
                        reason="navsim: bad map CRS")
    return int(row[1])


def read_features(conn: sqlite3.Connection, path: Path, layer: str) -> FeatureTable:
    """All rows of a feature table. Missing layers and unreadable geometries raise DataError naming the layer."""
    geom = conn.execute(
        "SELECT column_name, srs_id FROM gpkg_geometry_columns WHERE lower(table_name) = lower(?)", (layer,)
    ).fetchone()
    if geom is None:
        raise DataError(path, layer, "a feature layer of the nuPlan map", reason="navsim: map layer missing")
    geom_col, srs_id = geom
    info = conn.execute(f"PRAGMA table_info({_quoted(layer)})").fetchall()
    pk = next((c[1] for c in info if c[5]), None)
    names = [c[1] for c in info if c[1] != geom_col]
    selected = ", ".join(_quoted(n) for n in [*names, geom_col])
    rows = conn.execute(f"SELECT {selected} FROM {_quoted(layer)}").fetchall()
    columns = {("fid" if n == pk else n): [r[i] for r in rows] for i, n in enumerate(names)}
    wkb = np.empty(len(rows), dtype=object)
    for i, r in enumerate(rows):
        blob = r[-1]
        try:
            wkb[i] = None if blob is None else gpkg_wkb(blob)
        except ValueError as e:
            fid = columns["fid"][i] if "fid" in columns else i
            raise DataError(path, f"{layer}[fid={fid}].{geom_col}",
                            f"a GeoPackage geometry blob ({e})", reason="navsim: bad map geometry") from None
    try:
        geometry = shapely.from_wkb(wkb)
    except shapely.errors.GEOSException as e:
        raise DataError(path, f"{layer}.{geom_col}", f"valid WKB ({e})", reason="navsim: bad map geometry") from None
    return FeatureTable(columns=columns, geometry=geometry, srs_id=int(srs_id))


def read_attribute(conn: sqlite3.Connection, path: Path, table: str, key: str) -> str:
    """`value` of the row with `key` in a key/value attribute table (nuPlan's `meta`)."""
    try:
        row = conn.execute(f"SELECT value FROM {_quoted(table)} WHERE key = ?", (key,)).fetchone()
    except sqlite3.DatabaseError:
        row = None
    if row is None:
        raise DataError(path, f"{table}.{key}", f"a '{key}' row in the '{table}' table", reason="navsim: bad map meta")
    return str(row[0])


def connect(path: str | Path):
    """Context manager over a read-only GeoPackage connection."""
    return closing(_open(path))
