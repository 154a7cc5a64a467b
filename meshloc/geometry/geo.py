"""Georeferencing: WGS84 <-> projected CRS <-> local frame, grid convergence and headings.

Frames (DATASET.md):

- WGS84: latitude, longitude in degrees, ``alt`` in metres in the *map's* vertical reference.
  Heights are not transformed: ``crs z = alt`` (priors.csv uses the map's vertical reference).
- CRS: the map's projected CRS (any string pyproj accepts), x = easting, y = northing.
- local: ``local = crs - origin`` in float64; geometry is stored as float32 offsets from it.

Angles. A local *yaw* is a grid azimuth (degrees clockwise from local +y = grid north,
see :mod:`meshloc.geometry.pose`). A *heading* is degrees clockwise from TRUE north. The grid
convergence ``gamma`` at a point is the clockwise angle from true north to grid north, so a
direction with grid azimuth ``yaw`` has true azimuth::

    heading = yaw + gamma        yaw = heading - gamma

In the northern hemisphere of a transverse Mercator zone meridians converge towards the
pole, so east of the central meridian a meridian, drawn on the grid, leans west as it goes
north: true north lies at grid azimuth ``-gamma < 0``, grid north lies clockwise (east) of
true north and ``gamma ~ (lon - lon0) sin(lat) > 0``; west of it ``gamma < 0`` (Toufeng,
2 deg west of UTM 51N's 123 E: ``gamma = -0.856 deg``). ``gamma`` and the scale factor are
PROJ's (``proj_factors``, through :meth:`pyproj.Proj.get_factors`), whose
``meridian_convergence`` has this sign; it needs no per-projection formula. PROJ takes
lat/lon on the projection's own datum, so WGS84 points are moved there first; the small
turn between the two datums' meridians is not modelled (none for CRSs on WGS84, ETRS89 or
RGF93; about 1e-3 deg for OSGB36).

Earth-centred coordinates (ECEF, EPSG:4978: 3D Tiles' frame) go to WGS84 latitude,
longitude and *ellipsoidal* height (EPSG:4979) through PROJ, and on to the CRS with
``crs z = h``, all in float64. A map whose vertical reference is not the ellipsoid (NAP,
DHHN2016, ...) would need a geoid offset there; none is applied.

Transformers are built lazily and cached on each :class:`GeoFrame` (pyproj transformers
are not free to build and are not shared between threads, so there is no module cache).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from meshloc.errors import InputError, MeshlocError


class GeoError(MeshlocError, ValueError):
    """A georeferencing problem: no CRS, an unknown or unsuitable CRS, bad coordinates."""


class LatLonAlt(NamedTuple):
    """WGS84 degrees and height in the map's vertical reference (floats or arrays)."""

    lat: Any
    lon: Any
    alt: Any


def _as_float_or_array(a: np.ndarray, scalar: bool):
    return float(a) if scalar else a


@dataclass(frozen=True, eq=False)
class GeoFrame:
    """The georeferencing of a map: projected ``crs`` (or None) and float64 ``origin`` in it."""

    crs: str | None = None
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        origin = np.array(self.origin, dtype=np.float64).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise GeoError(f"origin must be 3 finite numbers, got {np.asarray(self.origin).tolist()}")
        origin.setflags(write=False)  # cached transforms depend on it
        object.__setattr__(self, "origin", origin)
        if self.crs is not None:
            if not isinstance(self.crs, str) or not self.crs.strip():
                raise GeoError(f"crs must be a non-empty string or None, got {self.crs!r}")
            _ = self._horizontal_crs  # validate now: a typo should fail where it is written

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dataset_json(cls, d: dict, path: str | Path | None = None) -> "GeoFrame":
        """From a parsed dataset.json (``crs`` may be null, ``origin`` defaults to 0).

        Problems raise :class:`InputError` naming ``path`` when it is given.
        """
        try:
            if not isinstance(d, dict):
                raise GeoError("dataset.json must hold a JSON object")
            origin = d.get("origin", [0.0, 0.0, 0.0])
            if origin is None:
                origin = [0.0, 0.0, 0.0]
            try:
                origin = np.asarray(origin, dtype=np.float64)
            except (TypeError, ValueError):
                raise GeoError(f"'origin' must be 3 numbers, got {origin!r}") from None
            return cls(d.get("crs"), origin)
        except GeoError as e:
            if path is None:
                raise
            raise InputError(path, str(e)) from None

    def to_json(self) -> dict:
        return {"crs": self.crs, "origin": self.origin.tolist()}

    # ------------------------------------------------------------------ pyproj objects
    @property
    def is_georeferenced(self) -> bool:
        return self.crs is not None

    def _require_crs(self, what: str) -> None:
        if self.crs is None:
            raise GeoError(f"{what} needs a georeferenced map, but this map has no CRS (crs is null)")

    @cached_property
    def _horizontal_crs(self):
        """The projected (horizontal) part of the CRS; a compound CRS's vertical part is ignored
        because heights pass through unchanged."""
        import pyproj
        from pyproj.exceptions import CRSError

        self._require_crs("a CRS")
        try:
            crs = pyproj.CRS.from_user_input(self.crs)
        except CRSError as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise GeoError(f"unknown CRS {self.crs!r}: {msg}") from None
        if crs.is_compound:
            crs = next((c for c in crs.sub_crs_list if c.is_projected), crs)
        if not crs.is_projected:
            raise GeoError(f"CRS {self.crs!r} is not a projected CRS (x/y must be metres east/north)")
        return crs

    @cached_property
    def _to_crs(self):
        import pyproj

        return pyproj.Transformer.from_crs("EPSG:4326", self._horizontal_crs, always_xy=True)

    @cached_property
    def _from_crs(self):
        import pyproj

        return pyproj.Transformer.from_crs(self._horizontal_crs, "EPSG:4326", always_xy=True)

    @cached_property
    def _ecef_to_geodetic(self):
        import pyproj

        return pyproj.Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)

    @cached_property
    def _geodetic_to_ecef(self):
        import pyproj

        return pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)

    @cached_property
    def _to_base_geographic(self):
        import pyproj

        # PROJ's factors take lon/lat on the projection's own datum (RGF93, OSGB36, ...)
        return pyproj.Transformer.from_crs("EPSG:4326", self._horizontal_crs.geodetic_crs, always_xy=True)

    @cached_property
    def _projection(self):
        import pyproj

        return pyproj.Proj(self._horizontal_crs)

    def _factors(self, lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """PROJ's (meridian convergence, meridional scale) at WGS84 lat/lon (arrays of one shape)."""
        if lat.size == 0:  # PROJ refuses empty buffers
            return np.zeros(lat.shape), np.zeros(lat.shape)
        # copies: pyproj reads the buffers, and a broadcast view's buffer holds one value
        blon, blat = self._to_base_geographic.transform(np.array(lon), np.array(lat))
        f = self._projection.get_factors(blon, blat)
        return np.asarray(f.meridian_convergence, np.float64), np.asarray(f.meridional_scale, np.float64)

    # ------------------------------------------------------------------ points
    def crs_to_local(self, xyz) -> np.ndarray:
        """CRS coordinates (..., 3) -> local float64 (..., 3)."""
        return np.asarray(xyz, dtype=np.float64) - self.origin

    def local_to_crs(self, xyz) -> np.ndarray:
        """Local coordinates (..., 3) -> CRS float64 (..., 3)."""
        return np.asarray(xyz, dtype=np.float64) + self.origin

    def wgs84_to_crs(self, lat, lon, alt=0.0) -> np.ndarray:
        """WGS84 degrees (+ height) -> CRS (..., 3); scalars give shape (3,). ``z = alt``."""
        self._require_crs("converting latitude/longitude")
        lat, lon, alt = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (lat, lon, alt)))
        if np.any(np.abs(lat) > 90) or np.any(np.abs(lon) > 360):
            raise GeoError("latitude must be in [-90, 90] and longitude in degrees (lat/lon swapped?)")
        x, y = self._to_crs.transform(lon, lat)
        out = np.stack([np.asarray(x, np.float64), np.asarray(y, np.float64), alt.astype(np.float64)], -1)
        if not np.all(np.isfinite(out)):
            raise GeoError(f"latitude/longitude outside the domain of CRS {self.crs!r}")
        return out

    def crs_to_wgs84(self, xyz) -> LatLonAlt:
        """CRS (..., 3) -> WGS84 (lat, lon, alt); floats for a single point."""
        self._require_crs("converting to latitude/longitude")
        xyz = np.asarray(xyz, dtype=np.float64)
        if xyz.shape[-1] != 3:
            raise GeoError(f"expected points with 3 coordinates, got shape {xyz.shape}")
        scalar = xyz.ndim == 1
        lon, lat = self._from_crs.transform(xyz[..., 0], xyz[..., 1])
        lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
        alt = xyz[..., 2].copy()
        return LatLonAlt(*(_as_float_or_array(a, scalar) for a in (lat, lon, alt)))

    def ecef_to_wgs84(self, xyz) -> LatLonAlt:
        """Earth-centred (EPSG:4978) (..., 3) -> WGS84 (lat, lon, ellipsoidal height); needs no CRS."""
        xyz = np.asarray(xyz, dtype=np.float64)
        if xyz.shape[-1] != 3:
            raise GeoError(f"expected points with 3 coordinates, got shape {xyz.shape}")
        scalar = xyz.ndim == 1
        if xyz.size == 0:
            z = np.zeros(xyz.shape[:-1])
            return LatLonAlt(z, z.copy(), z.copy())
        lon, lat, h = self._ecef_to_geodetic.transform(xyz[..., 0].copy(), xyz[..., 1].copy(), xyz[..., 2].copy())
        return LatLonAlt(*(_as_float_or_array(np.asarray(a, np.float64), scalar) for a in (lat, lon, h)))

    def wgs84_to_ecef(self, lat, lon, h=0.0) -> np.ndarray:
        """WGS84 degrees + ellipsoidal height -> earth-centred (EPSG:4978) (..., 3); needs no CRS."""
        lat, lon, h = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (lat, lon, h)))
        if lat.size == 0:
            return np.zeros(lat.shape + (3,))
        x, y, z = self._geodetic_to_ecef.transform(lon.copy(), lat.copy(), h.copy())
        return np.stack([np.asarray(c, np.float64) for c in (x, y, z)], -1)

    def ecef_to_local(self, xyz) -> np.ndarray:
        """Earth-centred (..., 3) -> local float64 (..., 3), through WGS84 and the CRS (``z = h - origin z``)."""
        lat, lon, h = self.ecef_to_wgs84(xyz)
        return self.wgs84_to_local(lat, lon, h)

    def local_to_ecef(self, xyz) -> np.ndarray:
        """Local (..., 3) -> earth-centred float64 (..., 3); the inverse of :meth:`ecef_to_local`."""
        lat, lon, alt = self.local_to_wgs84(xyz)
        return self.wgs84_to_ecef(lat, lon, alt)

    def wgs84_to_local(self, lat, lon, alt=0.0) -> np.ndarray:
        """WGS84 degrees (+ height) -> local float64 (..., 3)."""
        return self.crs_to_local(self.wgs84_to_crs(lat, lon, alt))

    def local_to_wgs84(self, xyz) -> LatLonAlt:
        """Local (..., 3) -> WGS84 (lat, lon, alt)."""
        return self.crs_to_wgs84(self.local_to_crs(xyz))

    # ------------------------------------------------------------------ angles
    def convergence_deg(self, lat, lon):
        """Grid convergence at WGS84 lat/lon: clockwise angle from true north to grid north.

        PROJ's ``meridian_convergence``. Zero for an ungeoreferenced map (there the local +y
        axis is the only north there is).
        """
        scalar = np.ndim(lat) == 0 and np.ndim(lon) == 0
        lat, lon = np.broadcast_arrays(np.asarray(lat, np.float64), np.asarray(lon, np.float64))
        if self.crs is None:
            return _as_float_or_array(np.zeros(lat.shape), scalar)
        return _as_float_or_array(self._factors(lat, lon)[0], scalar)

    def convergence_at_local(self, xyz):
        """Grid convergence (degrees) at local point(s) (..., 3)."""
        if self.crs is None:
            xyz = np.asarray(xyz, np.float64)
            return 0.0 if xyz.ndim == 1 else np.zeros(xyz.shape[:-1])
        lat, lon, _ = self.local_to_wgs84(xyz)
        return self.convergence_deg(lat, lon)

    def yaw_to_heading(self, yaw_deg, at_local):
        """Local yaw (grid azimuth) at local point(s) -> heading clockwise from true north, [0, 360)."""
        h = np.asarray(yaw_deg, np.float64) + self.convergence_at_local(at_local)
        h = np.mod(h, 360.0)
        return float(h) if np.ndim(h) == 0 else h

    def heading_to_yaw(self, heading_deg, at_local):
        """Heading clockwise from true north at local point(s) -> local yaw (grid azimuth), [0, 360)."""
        y = np.asarray(heading_deg, np.float64) - self.convergence_at_local(at_local)
        y = np.mod(y, 360.0)
        return float(y) if np.ndim(y) == 0 else y

    def scale_factor(self, lat, lon):
        """Point scale factor k of the projection along the meridian (grid metres per ground metre).

        PROJ's ``meridional_scale``; maps use conformal projections, where it equals the
        scale along the parallel.
        """
        self._require_crs("a scale factor")
        scalar = np.ndim(lat) == 0 and np.ndim(lon) == 0
        lat, lon = np.broadcast_arrays(np.asarray(lat, np.float64), np.asarray(lon, np.float64))
        return _as_float_or_array(self._factors(lat, lon)[1], scalar)


def enu_to_ecef(lat: float, lon: float, h: float = 0.0) -> np.ndarray:
    """The 4x4 float64 transform from the east-north-up frame at a WGS84 point to earth-centred
    coordinates (columns: east, north, up, the point); 3D Tiles' usual root ``transform``."""
    la, lo = np.radians(lat), np.radians(lon)
    east = np.array([-np.sin(lo), np.cos(lo), 0.0])
    north = np.array([-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)])
    up = np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = east, north, up
    T[:3, 3] = GeoFrame().wgs84_to_ecef(lat, lon, h)
    return T
