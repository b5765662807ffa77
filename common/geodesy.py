"""WGS84 geodetic <-> ECEF <-> local NED, pure math.

Altitudes are heights above the WGS84 ellipsoid (no geoid model); the project
calls them "AMSL" as PX4 SITL does. Angles in degrees unless a name says rad.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

WGS84_A_M = 6378137.0                       # semi-major axis
WGS84_F = 1.0 / 298.257223563               # flattening
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)     # semi-minor axis
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)        # first eccentricity squared
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)     # second eccentricity squared


def geodetic_to_ecef_rad(lat_rad: float, lon_rad: float, alt_m: float) -> tuple[float, float, float]:
    """ECEF position (m) of a geodetic point, scalar fast path (radians, tuple)."""
    s, c = math.sin(lat_rad), math.cos(lat_rad)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)   # prime-vertical radius
    r = (n + alt_m) * c
    return r * math.cos(lon_rad), r * math.sin(lon_rad), (n * (1.0 - WGS84_E2) + alt_m) * s


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
    """ECEF position (m) of a geodetic point."""
    return np.array(geodetic_to_ecef_rad(math.radians(lat_deg), math.radians(lon_deg), alt_m))


def ecef_to_geodetic(p_ecef_m) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) of an ECEF position: Bowring's latitude estimate
    refined by fixed-point iteration (sub-nanometre for any terrestrial point)."""
    x, y, z = (float(v) for v in p_ecef_m)
    lon = math.atan2(y, x)
    rho = math.hypot(x, y)
    beta = math.atan2(z * WGS84_A_M, rho * WGS84_B_M)      # parametric latitude
    lat = math.atan2(z + WGS84_EP2 * WGS84_B_M * math.sin(beta) ** 3,
                     rho - WGS84_E2 * WGS84_A_M * math.cos(beta) ** 3)
    for _ in range(4):
        s = math.sin(lat)
        n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)
        lat_new = math.atan2(z + WGS84_E2 * n * s, rho)
        done = abs(lat_new - lat) < 1e-15
        lat = lat_new
        if done:
            break
    s, c = math.sin(lat), math.cos(lat)
    alt = rho * c + z * s - WGS84_A_M * math.sqrt(1.0 - WGS84_E2 * s * s)   # valid at the poles too
    return math.degrees(lat), math.degrees(lon), alt


def ned_from_ecef_rows_rad(lat_rad: float, lon_rad: float) -> tuple[tuple[float, float, float], ...]:
    """ned_from_ecef_matrix as nested tuples, scalar fast path (radians)."""
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    so, co = math.sin(lon_rad), math.cos(lon_rad)
    return ((-sl * co, -sl * so, cl),
            (-so, co, 0.0),
            (-cl * co, -cl * so, -sl))


def ned_from_ecef_matrix(lat_deg: float, lon_deg: float) -> np.ndarray:
    """Rotation matrix C such that v_ned = C @ v_ecef for the local geodetic NED
    frame at (lat, lon); its transpose maps NED to ECEF."""
    return np.array(ned_from_ecef_rows_rad(math.radians(lat_deg), math.radians(lon_deg)))


@dataclass(frozen=True)
class LocalNed:
    """A local NED frame with its origin at a geodetic point (x north, y east,
    z down along the ellipsoid normal at the origin)."""
    lat0_deg: float
    lon0_deg: float
    alt0_m: float
    p0_ecef_m: np.ndarray = field(init=False, repr=False, compare=False)
    c_ned_ecef: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "p0_ecef_m", geodetic_to_ecef(self.lat0_deg, self.lon0_deg, self.alt0_m))
        object.__setattr__(self, "c_ned_ecef", ned_from_ecef_matrix(self.lat0_deg, self.lon0_deg))

    def ned_from_ecef(self, p_ecef_m) -> np.ndarray:
        """NED position (m) of an ECEF position."""
        return self.c_ned_ecef @ (np.asarray(p_ecef_m, dtype=float) - self.p0_ecef_m)

    def ecef_from_ned(self, p_ned_m) -> np.ndarray:
        """ECEF position (m) of a NED position."""
        return self.p0_ecef_m + self.c_ned_ecef.T @ np.asarray(p_ned_m, dtype=float)

    def ned_from_geodetic(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """NED position (m) of a geodetic point."""
        return self.ned_from_ecef(geodetic_to_ecef(lat_deg, lon_deg, alt_m))

    def geodetic_from_ned(self, p_ned_m) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m) of a NED position."""
        return ecef_to_geodetic(self.ecef_from_ned(p_ned_m))

    def ned_from_local_ned_matrix(self, lat_deg: float, lon_deg: float) -> np.ndarray:
        """Rotation taking vectors in the local NED frame at (lat, lon) into this
        frame (identity at the origin; differs by ~1.6e-4 rad per km of offset)."""
        return self.c_ned_ecef @ ned_from_ecef_matrix(lat_deg, lon_deg).T


@functools.lru_cache(maxsize=64)
def _frame_at(lat0_deg: float, lon0_deg: float, alt0_m: float) -> LocalNed:
    """The LocalNed of an origin, made once (the FCU converts at its home 50 times a second)."""
    return LocalNed(lat0_deg, lon0_deg, alt0_m)


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float,
                    lat0_deg: float, lon0_deg: float, alt0_m: float) -> np.ndarray:
    """NED position (m) of a geodetic point in the frame with origin (lat0, lon0, alt0)."""
    return _frame_at(float(lat0_deg), float(lon0_deg), float(alt0_m)).ned_from_geodetic(lat_deg, lon_deg, alt_m)


def ned_to_geodetic(p_ned_m, lat0_deg: float, lon0_deg: float, alt0_m: float) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) of a NED position in the frame with origin (lat0, lon0, alt0)."""
    return _frame_at(float(lat0_deg), float(lon0_deg), float(alt0_m)).geodetic_from_ned(p_ned_m)


def offset_geodetic(lat_deg: float, lon_deg: float, alt_m: float, d_ned_m) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) of the point displaced by d_ned_m (local NED at the point)."""
    return ned_to_geodetic(d_ned_m, lat_deg, lon_deg, alt_m)
