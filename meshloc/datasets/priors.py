"""priors.csv: the :class:`Prior` record (a GNSS-like position prior), its strict reader and writer.

The position columns depend on the map: ``lat,lon,alt`` (WGS84, height in the map's vertical
reference) for a georeferenced one, local ``x,y,z`` for ``crs: null``; the other columns are
accuracies and a heading. A file that does not say exactly that is refused with the line of
the first problem (see DATASET.md).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from meshloc.datasets.poses import parse_number
from meshloc.errors import InputError
from meshloc.geometry.geo import GeoError, GeoFrame

# position columns depend on whether the map is georeferenced
PRIOR_GEO_COLUMNS = ("lat", "lon", "alt")
PRIOR_LOCAL_COLUMNS = ("x", "y", "z")
PRIOR_OTHER_COLUMNS = ("h_acc_m", "v_acc_m", "heading_deg", "heading_acc_deg")


@dataclass(frozen=True, eq=False)
class Prior:
    """A GNSS-like position prior (one priors.csv row).

    Georeferenced maps give ``lat``/``lon`` (WGS84 degrees) and ``alt`` (the map's vertical
    reference); maps with ``crs: null`` give ``x``/``y``/``z`` in the local frame instead.
    ``local_xyz`` is the position in the local frame either way (z is NaN when no height was
    given) and ``local_yaw_deg`` the heading as a grid azimuth (see :mod:`meshloc.geometry.pose`).
    """

    name: str
    lat: float | None = None
    lon: float | None = None
    alt: float | None = None
    h_acc_m: float | None = None
    v_acc_m: float | None = None
    heading_deg: float | None = None
    heading_acc_deg: float | None = None
    x: float | None = None
    y: float | None = None
    z: float | None = None
    local_xyz: np.ndarray | None = None
    local_yaw_deg: float | None = None

    @property
    def has_height(self) -> bool:
        return self.alt is not None or self.z is not None

    def with_frame(self, frame: GeoFrame | None) -> "Prior":
        """Fill ``local_xyz`` / ``local_yaw_deg`` from the position columns."""
        if frame is None or not frame.is_georeferenced:  # local: heading is relative to local +y
            if self.x is None or self.y is None:
                return self
            z = np.nan if self.z is None else self.z
            return replace(self, local_xyz=np.array([self.x, self.y, z]), local_yaw_deg=self.heading_deg)
        if self.lat is None or self.lon is None:
            return self
        xyz = frame.wgs84_to_local(self.lat, self.lon, 0.0 if self.alt is None else self.alt)
        yaw = None if self.heading_deg is None else frame.heading_to_yaw(self.heading_deg, xyz)
        if self.alt is None:
            xyz[2] = np.nan
        return replace(self, local_xyz=xyz, local_yaw_deg=yaw)

    @classmethod
    def from_local(cls, name: str, xyz: Sequence[float], frame: GeoFrame | None = None,
                   **accuracy: float | None) -> "Prior":
        """A prior at a local-frame position; lat/lon/alt are filled in for a georeferenced ``frame``."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(3)
        if frame is None or not frame.is_georeferenced:
            return cls(name, x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]), **accuracy).with_frame(None)
        lat, lon, alt = frame.local_to_wgs84(xyz)
        return cls(name, lat=lat, lon=lon, alt=alt, **accuracy).with_frame(frame)


def read_priors_csv(path: str | Path, frame: GeoFrame, names: set[str] | None = None) -> dict[str, Prior]:
    """Parse priors.csv (header row first; empty fields are None) of a map with georeferencing ``frame``."""
    path = Path(path)
    georeferenced = frame.is_georeferenced
    pos_cols = PRIOR_GEO_COLUMNS if georeferenced else PRIOR_LOCAL_COLUMNS
    other_pos = PRIOR_LOCAL_COLUMNS if georeferenced else PRIOR_GEO_COLUMNS
    allowed = ("name",) + pos_cols + PRIOR_OTHER_COLUMNS
    header: list[str] | None = None
    out: dict[str, Prior] = {}
    seen: dict[str, int] = {}
    for lineno, row in _csv_rows(path):
        if header is None:
            header = [c.strip() for c in row]
            for c in header:
                if c in other_pos:
                    why = "the map has a CRS: give lat,lon,alt" if georeferenced else \
                        "the map has no CRS (crs: null): give local x,y,z"
                    raise InputError(path, f"column {c!r} not allowed: {why}", lineno)
                if c not in allowed:
                    raise InputError(path, f"unknown column {c!r}; expected {','.join(allowed)}", lineno)
            dup = sorted({c for c in header if header.count(c) > 1})
            if dup:
                raise InputError(path, f"duplicate column {dup[0]!r}", lineno)
            need = ["name", *pos_cols[:2]]
            lacking = [c for c in need if c not in header]
            if lacking:
                raise InputError(path, f"header lacks column{'s' if len(lacking) > 1 else ''} {','.join(lacking)}",
                                 lineno)
            continue
        if len(row) != len(header):
            raise InputError(path, f"expected {len(header)} fields, got {len(row)}", lineno)
        rec = {c: v.strip() for c, v in zip(header, row)}
        name = rec.pop("name")
        if not name:
            raise InputError(path, "empty name", lineno)
        if name in seen:
            raise InputError(path, f"duplicate name {name!r} (first on line {seen[name]})", lineno)
        if names is not None and name not in names:
            raise InputError(path, f"name {name!r} is not in the query list", lineno)
        vals: dict[str, float | None] = {}
        for c, v in rec.items():
            vals[c] = None if v == "" else parse_number(v, c, path, lineno)
        for c in pos_cols[:2]:
            if vals[c] is None:
                raise InputError(path, f"{c} is empty", lineno)
        _check_prior_ranges(vals, path, lineno)
        seen[name] = lineno
        try:
            out[name] = Prior(name, **vals).with_frame(frame)
        except GeoError as e:
            raise InputError(path, str(e), lineno) from None
    if header is None:
        raise InputError(path, "empty file: expected a header row")
    return out


def priors_csv(georeferenced: bool, priors: Sequence[Prior]) -> str:
    """The text of priors.csv: lat,lon,alt columns for a georeferenced map, else local x,y,z."""
    pos = PRIOR_GEO_COLUMNS if georeferenced else PRIOR_LOCAL_COLUMNS
    cols = ("name",) + pos + PRIOR_OTHER_COLUMNS
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")  # quotes a name that holds a comma
    w.writerow(cols)
    for p in priors:
        if getattr(p, pos[0]) is None or getattr(p, pos[1]) is None:
            raise ValueError(f"prior {p.name!r} has no {pos[0]}/{pos[1]} (the map is "
                             f"{'georeferenced' if georeferenced else 'local'})")
        vals = [getattr(p, c) for c in cols[1:]]
        w.writerow([p.name] + ["" if v is None else repr(float(v)) for v in vals])
    return buf.getvalue()


def _csv_rows(path: Path):
    """(line number, fields) per CSV line, skipping blank and '#' lines (one record per line)."""
    for lineno, raw in _text_lines(path):
        s = raw.strip()
        if s and not s.startswith("#"):
            yield lineno, next(csv.reader([raw]))


def _text_lines(path: Path):
    try:
        text = path.read_text(encoding="utf-8-sig")  # tolerate a BOM from spreadsheet exports
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {e}") from None
    return enumerate(text.splitlines(), start=1)


def _check_prior_ranges(v: dict[str, float | None], path: Path, line: int) -> None:
    if v.get("lat") is not None and not -90 <= v["lat"] <= 90:
        raise InputError(path, f"lat {v['lat']} is outside [-90, 90]", line)
    if v.get("lon") is not None and not -180 <= v["lon"] <= 180:
        raise InputError(path, f"lon {v['lon']} is outside [-180, 180]", line)
    for c in ("h_acc_m", "v_acc_m"):
        if v.get(c) is not None and v[c] <= 0:
            raise InputError(path, f"{c} must be positive, got {v[c]}", line)
    if v.get("heading_acc_deg") is not None and v["heading_acc_deg"] < 0:
        raise InputError(path, f"heading_acc_deg must be >= 0, got {v['heading_acc_deg']}", line)
