"""GeoFrame against pyproj, known projection constants and geodesics on the ellipsoid."""

from __future__ import annotations

import numpy as np
import pyproj
import pytest

from meshloc.errors import InputError
from meshloc.geometry.geo import GeoError, GeoFrame

GEOD = pyproj.Geod(ellps="WGS84")

# (crs, origin, sample points (lat, lon)) at real places
SITES = {
    "utm51n_toufeng": ("EPSG:32651", [292500.0, 2730800.0, 0.0],
                       [(24.68094437, 120.95056248), (24.70, 120.93), (24.66, 120.97)]),
    "lambert93_paris": ("EPSG:2154", [652000.0, 6862000.0, 0.0],
                        [(48.8566, 2.3522), (48.8462, 2.3372), (48.90, 2.25)]),
    "utm33n_tromso": ("EPSG:32633", [660000.0, 7730000.0, 0.0],  # 69.65 N, 4 deg east of 15 E
                      [(69.6496, 18.9560), (69.68, 18.90), (78.22, 15.65)]),
}


def _metres_between(lat1, lon1, lat2, lon2) -> np.ndarray:
    return np.asarray(GEOD.inv(lon1, lat1, lon2, lat2)[2])


@pytest.fixture(params=sorted(SITES))
def site(request):
    crs, origin, pts = SITES[request.param]
    lat, lon = np.array(pts).T
    return GeoFrame(crs, np.array(origin)), crs, lat, lon


def test_wgs84_to_local_matches_pyproj(site):
    frame, crs, lat, lon = site
    alt = np.array([57.0, 112.9, -3.5])
    ref = pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    x, y = ref.transform(lon, lat)
    local = frame.wgs84_to_local(lat, lon, alt)
    np.testing.assert_allclose(local[:, 0], np.asarray(x) - frame.origin[0], atol=1e-6)
    np.testing.assert_allclose(local[:, 1], np.asarray(y) - frame.origin[1], atol=1e-6)
    np.testing.assert_array_equal(local[:, 2], alt - frame.origin[2])  # heights pass through
    # scalar input gives one point with the same numbers
    p0 = frame.wgs84_to_local(float(lat[0]), float(lon[0]), float(alt[0]))
    assert p0.shape == (3,)
    np.testing.assert_allclose(p0, local[0], atol=1e-9)


def test_projection_constants():
    # independent of pyproj's implementation: the definitions of the projections
    utm = GeoFrame("EPSG:32651")
    np.testing.assert_allclose(utm.wgs84_to_crs(0.0, 123.0, 5.0), [500000.0, 0.0, 5.0], atol=1e-6)
    l93 = GeoFrame("EPSG:2154")  # lat_0 46.5, lon_0 3, x_0 700 km, y_0 6600 km
    np.testing.assert_allclose(l93.wgs84_to_crs(46.5, 3.0), [700000.0, 6600000.0, 0.0], atol=1e-3)


def test_round_trip_below_a_millimetre(site):
    frame, _, lat, lon = site
    alt = np.array([10.0, 200.0, 1500.0])
    back = frame.local_to_wgs84(frame.wgs84_to_local(lat, lon, alt))
    assert _metres_between(lat, lon, back.lat, back.lon).max() < 1e-3
    np.testing.assert_allclose(back.alt, alt, atol=1e-9)
    # and local -> wgs84 -> local on a 10 km grid around the origin
    g = np.stack(np.meshgrid(np.linspace(-5e3, 5e3, 5), np.linspace(-5e3, 5e3, 5), [30.0]), -1).reshape(-1, 3)
    ll = frame.local_to_wgs84(g)
    assert np.abs(frame.wgs84_to_local(ll.lat, ll.lon, ll.alt) - g).max() < 1e-3
    single = frame.local_to_wgs84(g[0])
    assert isinstance(single.lat, float) and abs(single.lat - ll.lat[0]) < 1e-12


def _geodesic_heading(frame: GeoFrame, p_local: np.ndarray, yaw_deg: float) -> float:
    """Forward azimuth on the ellipsoid of a 1 m step along grid azimuth ``yaw`` in the CRS."""
    a = np.radians(yaw_deg)
    q_local = p_local + np.array([np.sin(a), np.cos(a), 0.0])
    p, q = frame.local_to_wgs84(p_local), frame.local_to_wgs84(q_local)
    return float(GEOD.inv(p.lon, p.lat, q.lon, q.lat)[0]) % 360


def _angle_diff(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + 180) % 360 - 180)


def test_yaw_to_heading_matches_geodesic_azimuth(site):
    frame, _, lat, lon = site
    for la, lo in zip(lat, lon):
        p = frame.wgs84_to_local(la, lo, 50.0)
        for yaw in (0.0, 37.0, 90.0, 181.0, 300.0):
            h = frame.yaw_to_heading(yaw, p)
            assert _angle_diff(h, _geodesic_heading(frame, p, yaw)) < 0.01
            assert _angle_diff(frame.heading_to_yaw(h, p), yaw) < 1e-9


def test_convergence_zero_on_central_meridian_and_signed_off_it():
    utm51 = GeoFrame("EPSG:32651")
    assert abs(utm51.convergence_deg(24.68, 123.0)) < 1e-6
    # west of the central meridian in the north: grid north is west of true north
    g = utm51.convergence_deg(24.68094437, 120.95056248)
    assert g < 0
    assert abs(g - (-0.856)) < 1e-3  # the value the odm-toufeng README quotes
    # spherical approximation gamma ~ atan(tan(dlon) sin(lat)) to a few 1e-3 deg
    assert abs(g - np.degrees(np.arctan(np.tan(np.radians(120.95056248 - 123)) * np.sin(np.radians(24.68094437))))) < 5e-3
    # east of the meridian: positive; southern hemisphere zone flips the sign
    assert utm51.convergence_deg(30.0, 125.0) > 0.5
    utm51s = GeoFrame("EPSG:32751")
    assert utm51s.convergence_deg(-30.0, 125.0) < -0.5
    utm33 = GeoFrame("EPSG:32633")
    assert abs(utm33.convergence_deg(69.65, 15.0)) < 1e-6
    assert utm33.convergence_deg(69.6496, 18.956) == pytest.approx(3.71, abs=0.02)


def _lcc_cone_constant(lat1, lat2, a=6378137.0, f=1 / 298.257222101) -> float:
    """n of a 2-standard-parallel Lambert conformal conic on the ellipsoid (GRS80 by default)."""
    e = np.sqrt(f * (2 - f))

    def m(p):
        return np.cos(p) / np.sqrt(1 - (e * np.sin(p)) ** 2)

    def t(p):
        return np.tan(np.pi / 4 - p / 2) / ((1 - e * np.sin(p)) / (1 + e * np.sin(p))) ** (e / 2)

    p1, p2 = np.radians([lat1, lat2])
    return float((np.log(m(p1)) - np.log(m(p2))) / (np.log(t(p1)) - np.log(t(p2))))


def test_lambert93_convergence_is_cone_constant_times_dlon():
    frame = GeoFrame("EPSG:2154")
    n = _lcc_cone_constant(44.0, 49.0)
    assert n == pytest.approx(0.7256077650, abs=1e-8)  # IGN's published constant
    for lat, lon in [(48.8566, 2.3522), (43.3, 5.37), (48.58, 7.75)]:
        assert frame.convergence_deg(lat, lon) == pytest.approx(n * (lon - 3.0), abs=1e-6)


def _factors_by_step(crs: str, lat, lon, step_deg: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """(convergence, meridional scale) measured by projecting a short step along the meridian
    (the former implementation): its grid azimuth is the grid bearing of true north, -gamma."""
    to_crs = pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    lo, hi = lat - step_deg / 2, lat + step_deg / 2
    x0, y0 = to_crs.transform(lon, lo)
    x1, y1 = to_crs.transform(lon, hi)
    gamma = -np.degrees(np.arctan2(np.asarray(x1) - x0, np.asarray(y1) - y0))
    k = np.hypot(np.asarray(x1) - x0, np.asarray(y1) - y0) / np.asarray(GEOD.inv(lon, lo, lon, hi)[2])
    return gamma, k


def test_convergence_and_scale_match_a_step_along_the_meridian(site):
    # PROJ's factors against a measurement that shows the sign: true = grid + convergence
    frame, crs, lat, lon = site
    gamma, k = _factors_by_step(crs, lat, lon)
    np.testing.assert_allclose(frame.convergence_deg(lat, lon), gamma, rtol=0, atol=5e-9)
    np.testing.assert_allclose(frame.scale_factor(lat, lon), k, rtol=0, atol=3e-9)


def test_vectorised_equals_scalar(site):
    frame, _, lat, lon = site
    p = frame.wgs84_to_local(lat, lon, 0.0)
    yaws = np.array([10.0, 100.0, 350.0])
    hv = frame.yaw_to_heading(yaws, p)
    assert hv.shape == (3,)
    for i in range(3):
        assert frame.yaw_to_heading(float(yaws[i]), p[i]) == pytest.approx(hv[i], abs=1e-12)
    np.testing.assert_allclose(frame.convergence_at_local(p), frame.convergence_deg(lat, lon), atol=1e-9)


def test_transformers_are_cached_per_instance():
    a, b = GeoFrame("EPSG:32651"), GeoFrame("EPSG:32651")
    a.wgs84_to_crs(24.7, 120.9)
    assert a._to_crs is a._to_crs
    assert a._to_crs is not b._to_crs


def test_ungeoreferenced_frame():
    frame = GeoFrame(None, [0.0, 0.0, 0.0])
    assert not frame.is_georeferenced
    np.testing.assert_array_equal(frame.crs_to_local([1.0, 2.0, 3.0]), [1.0, 2.0, 3.0])
    for call in (lambda: frame.wgs84_to_local(48.0, 2.0), lambda: frame.local_to_wgs84([0.0, 0.0, 0.0])):
        with pytest.raises(GeoError, match="no CRS"):
            call()
    # no true north exists: the local +y axis is north
    assert frame.yaw_to_heading(33.0, np.zeros(3)) == 33.0


def test_bad_crs_and_origin():
    with pytest.raises(GeoError, match="unknown CRS 'EPSG:99999'"):
        GeoFrame("EPSG:99999")
    with pytest.raises(GeoError, match="not a projected CRS"):
        GeoFrame("EPSG:4326")
    with pytest.raises(GeoError, match="origin"):
        GeoFrame("EPSG:32651", [1.0, 2.0])
    # compound CRS: the vertical part is ignored, heights pass through
    frame = GeoFrame("EPSG:32651+5773")
    assert frame.wgs84_to_crs(24.68, 120.95, 100.0)[2] == 100.0


def test_from_dataset_json(tmp_path):
    d = {"name": "x", "crs": "EPSG:32651", "origin": [292500.0, 2730800.0, 0.0], "mesh": ["m.ply"]}
    frame = GeoFrame.from_dataset_json(d)
    assert frame.crs == "EPSG:32651" and frame.origin.dtype == np.float64
    np.testing.assert_array_equal(frame.origin, d["origin"])
    assert GeoFrame.from_dataset_json({"crs": None}).origin.tolist() == [0.0, 0.0, 0.0]
    path = tmp_path / "dataset.json"
    with pytest.raises(InputError, match="dataset.json: .*origin"):
        GeoFrame.from_dataset_json({"crs": "EPSG:32651", "origin": [1, 2]}, path=path)
    with pytest.raises(InputError, match="dataset.json: unknown CRS"):
        GeoFrame.from_dataset_json({"crs": "EPSG:nope", "origin": [0, 0, 0]}, path=path)
