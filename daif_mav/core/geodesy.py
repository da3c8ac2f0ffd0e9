"""WGS84 geodetic coordinates <-> a local NED frame, exact (through ECEF), no I/O.

A mission's waypoints and fence come in latitude / longitude (degrees) and altitude (m); the
companion flies in the autopilot's local NED frame, whose origin is the autopilot's EKF origin
(GPS_GLOBAL_ORIGIN, else its HOME_POSITION). ``geodetic_to_ned`` maps a point through
Earth-centred Earth-fixed coordinates onto the tangent plane at the origin (the same maths as
pymap3d's ``geodetic2ned``, against which the tests check it); ``ned_to_geodetic`` inverts it
(Bowring's closed form, refined by fixed-point iterations to well under a millimetre).
"""

from __future__ import annotations

import math

import numpy as np

#: WGS84 semi-major axis (m) and flattening
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def flat_offset(lat_deg: float, lon_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """(lat, lon) of the point ``north_m``, ``east_m`` from (lat, lon), flat earth on a sphere of
    the WGS84 semi-major axis (the emulator's and the fleet's one frame: kilometres, not hundreds)."""
    lat = lat_deg + math.degrees(north_m / WGS84_A)
    lon = lon_deg + math.degrees(east_m / (WGS84_A * max(math.cos(math.radians(lat_deg)), 1e-6)))
    return lat, lon


def flat_ne(lat_lon: tuple[float, float], ref: tuple[float, float]) -> tuple[float, float]:
    """(north, east) metres of ``lat_lon`` from ``ref``: the inverse of :func:`flat_offset`."""
    dn = math.radians(lat_lon[0] - ref[0]) * WGS84_A
    de = math.radians(lat_lon[1] - ref[1]) * WGS84_A * max(math.cos(math.radians(ref[0])), 1e-6)
    return dn, de


def geodetic_to_ecef(lat_deg, lon_deg, alt_m):
    """(x, y, z) in m of WGS84 latitude, longitude (degrees) and ellipsoid height (m)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    slat, clat = np.sin(lat), np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * slat * slat)
    x = (n + alt_m) * clat * np.cos(lon)
    y = (n + alt_m) * clat * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + alt_m) * slat
    return x, y, z


def ecef_to_geodetic(x, y, z):
    """Latitude, longitude (degrees), ellipsoid height (m) of an ECEF point (scalars)."""
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    ep2 = (WGS84_A ** 2 - WGS84_B ** 2) / WGS84_B ** 2
    theta = math.atan2(z * WGS84_A, p * WGS84_B)
    lat = math.atan2(z + ep2 * WGS84_B * math.sin(theta) ** 3, p - WGS84_E2 * WGS84_A * math.cos(theta) ** 3)
    for _ in range(3):  # Bowring is ~1e-9 rad off at aircraft heights; iterate to convergence
        n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * math.sin(lat) ** 2)
        alt = p / math.cos(lat) - n if abs(lat) < math.radians(89.0) else z / math.sin(lat) - n * (1 - WGS84_E2)
        lat = math.atan2(z, p * (1.0 - WGS84_E2 * n / (n + alt)))
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * math.sin(lat) ** 2)
    alt = p / math.cos(lat) - n if abs(lat) < math.radians(89.0) else z / math.sin(lat) - n * (1 - WGS84_E2)
    return math.degrees(lat), math.degrees(lon), alt


def geodetic_to_ned(lat_deg, lon_deg, alt_m, lat0_deg: float, lon0_deg: float, alt0_m: float):
    """North, east, down (m) of a point (or arrays of points) from the origin (lat0, lon0, alt0):
    the rotation of their ECEF difference onto the origin's tangent plane."""
    x, y, z = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
    x0, y0, z0 = geodetic_to_ecef(lat0_deg, lon0_deg, alt0_m)
    dx, dy, dz = x - x0, y - y0, z - z0
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    east = -so * dx + co * dy
    t = co * dx + so * dy
    up = cl * t + sl * dz
    north = -sl * t + cl * dz
    return north, east, -up


def ned_to_geodetic(n: float, e: float, d: float, lat0_deg: float, lon0_deg: float, alt0_m: float):
    """The inverse of :func:`geodetic_to_ned`: (lat, lon degrees, alt m) of a local NED point."""
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    up = -d
    t = cl * up - sl * n
    dz = sl * up + cl * n
    dx = co * t - so * e
    dy = so * t + co * e
    x0, y0, z0 = geodetic_to_ecef(lat0_deg, lon0_deg, alt0_m)
    return ecef_to_geodetic(float(x0 + dx), float(y0 + dy), float(z0 + dz))
