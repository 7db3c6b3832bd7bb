//! The map frame against the autopilot's local NED frame, and geodetic <-> local ENU on the
//! WGS-84 ellipsoid (through earth-centred, earth-fixed coordinates, not a flat-earth guess).

/// The map frame: map = (East, North, -Down) + `offset_m`, all in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapFrame {
    pub offset_m: [f64; 3],
}

impl MapFrame {
    /// A position in the autopilot's local NED frame as map coordinates.
    pub fn ned_to_map(&self, ned: [f64; 3]) -> [f64; 3] {
        let v = Self::ned_vector_to_map(ned);
        [
            v[0] + self.offset_m[0],
            v[1] + self.offset_m[1],
            v[2] + self.offset_m[2],
        ]
    }

    /// A map position in the autopilot's local NED frame.
    pub fn map_to_ned(&self, map: [f64; 3]) -> [f64; 3] {
        Self::map_vector_to_ned([
            map[0] - self.offset_m[0],
            map[1] - self.offset_m[1],
            map[2] - self.offset_m[2],
        ])
    }

    /// A NED vector (velocity, acceleration) in map axes; no offset.
    pub fn ned_vector_to_map(v: [f64; 3]) -> [f64; 3] {
        [v[1], v[0], -v[2]]
    }

    /// A map-axes vector in NED; no offset.
    pub fn map_vector_to_ned(v: [f64; 3]) -> [f64; 3] {
        [v[1], v[0], -v[2]]
    }
}

/// A WGS-84 position: degrees, and metres above the ellipsoid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geodetic {
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    pub altitude_m: f64,
}

const WGS84_A: f64 = 6_378_137.0;
const WGS84_F: f64 = 1.0 / 298.257_223_563;
const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);

fn to_ecef(p: &Geodetic) -> [f64; 3] {
    let (lat, lon) = (p.latitude_deg.to_radians(), p.longitude_deg.to_radians());
    let n = WGS84_A / (1.0 - WGS84_E2 * lat.sin().powi(2)).sqrt();
    [
        (n + p.altitude_m) * lat.cos() * lon.cos(),
        (n + p.altitude_m) * lat.cos() * lon.sin(),
        (n * (1.0 - WGS84_E2) + p.altitude_m) * lat.sin(),
    ]
}

fn from_ecef(x: [f64; 3]) -> Geodetic {
    let p = x[0].hypot(x[1]);
    let lon = x[1].atan2(x[0]);
    // Fixed-point iteration on latitude; it converges to below a micrometre within a few
    // steps for any point near the earth's surface.
    let mut lat = x[2].atan2(p * (1.0 - WGS84_E2));
    let mut alt = 0.0;
    for _ in 0..10 {
        let n = WGS84_A / (1.0 - WGS84_E2 * lat.sin().powi(2)).sqrt();
        // This form of the height stays well conditioned at the poles (where cos(lat) -> 0).
        alt = p * lat.cos() + x[2] * lat.sin() - WGS84_A * WGS84_A / n;
        let next = x[2].atan2(p * (1.0 - WGS84_E2 * n / (n + alt)));
        let done = (next - lat).abs() < 1e-15;
        lat = next;
        if done {
            break;
        }
    }
    Geodetic {
        latitude_deg: lat.to_degrees(),
        longitude_deg: lon.to_degrees(),
        altitude_m: alt,
    }
}

/// Rows of the ECEF -> ENU rotation at `origin`.
fn enu_axes(origin: &Geodetic) -> [[f64; 3]; 3] {
    let (lat, lon) = (
        origin.latitude_deg.to_radians(),
        origin.longitude_deg.to_radians(),
    );
    let (sl, cl, so, co) = (lat.sin(), lat.cos(), lon.sin(), lon.cos());
    [
        [-so, co, 0.0],
        [-sl * co, -sl * so, cl],
        [cl * co, cl * so, sl],
    ]
}

/// `p` in the East-North-Up frame tangent to the ellipsoid at `origin`.
pub fn geodetic_to_enu(origin: &Geodetic, p: &Geodetic) -> [f64; 3] {
    let (o, q) = (to_ecef(origin), to_ecef(p));
    let d = [q[0] - o[0], q[1] - o[1], q[2] - o[2]];
    let r = enu_axes(origin);
    [0, 1, 2].map(|i| r[i][0] * d[0] + r[i][1] * d[1] + r[i][2] * d[2])
}

/// The inverse of [`geodetic_to_enu`].
pub fn enu_to_geodetic(origin: &Geodetic, enu: [f64; 3]) -> Geodetic {
    let o = to_ecef(origin);
    let r = enu_axes(origin);
    // The rotation is orthonormal: its inverse is its transpose.
    let d = [0, 1, 2].map(|j| r[0][j] * enu[0] + r[1][j] * enu[1] + r[2][j] * enu[2]);
    from_ecef([o[0] + d[0], o[1] + d[1], o[2] + d[2]])
}

#[cfg(test)]
mod tests {
    use super::*;

    const ZURICH: Geodetic = Geodetic {
        latitude_deg: 47.3977,
        longitude_deg: 8.5456,
        altitude_m: 488.0,
    };

    fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() <= tol)
    }

    #[test]
    fn map_and_ned_positions_round_trip_with_an_offset() {
        let frame = MapFrame {
            offset_m: [10.0, -20.0, 3.0],
        };
        // 5 m north, 2 m east, 7 m up (down = -7).
        let ned = [5.0, 2.0, -7.0];
        let map = frame.ned_to_map(ned);
        assert_eq!(map, [12.0, -15.0, 10.0]);
        assert_eq!(frame.map_to_ned(map), ned);
        let back = frame.ned_to_map(frame.map_to_ned([-3.5, 8.25, 40.0]));
        assert_eq!(back, [-3.5, 8.25, 40.0]);
    }

    #[test]
    fn vectors_swap_axes_and_flip_down_without_offset() {
        let v = MapFrame::ned_vector_to_map([1.0, 2.0, 3.0]);
        assert_eq!(v, [2.0, 1.0, -3.0]);
        assert_eq!(MapFrame::map_vector_to_ned(v), [1.0, 2.0, 3.0]);
    }

    #[test]
    fn geodetic_round_trips_through_enu() {
        let origins = [
            ZURICH,
            Geodetic {
                latitude_deg: -33.9,
                longitude_deg: 151.2,
                altitude_m: 20.0,
            },
            Geodetic {
                latitude_deg: 89.9,
                longitude_deg: -179.5,
                altitude_m: 0.0,
            },
        ];
        for origin in origins {
            for enu in [
                [0.0, 0.0, 0.0],
                [1000.0, -250.0, 30.0],
                [-5000.0, 4000.0, -100.0],
            ] {
                let g = enu_to_geodetic(&origin, enu);
                let back = geodetic_to_enu(&origin, &g);
                assert!(close(back, enu, 1e-6), "{origin:?} {enu:?} -> {back:?}");
            }
            let p = Geodetic {
                latitude_deg: origin.latitude_deg - 0.01,
                longitude_deg: origin.longitude_deg + 0.02,
                altitude_m: origin.altitude_m + 55.0,
            };
            let g = enu_to_geodetic(&origin, geodetic_to_enu(&origin, &p));
            assert!((g.latitude_deg - p.latitude_deg).abs() < 1e-10, "{g:?}");
            assert!((g.longitude_deg - p.longitude_deg).abs() < 1e-10, "{g:?}");
            assert!((g.altitude_m - p.altitude_m).abs() < 1e-6, "{g:?}");
        }
    }

    /// Radii of curvature at a latitude: meridian and prime vertical (textbook formulas,
    /// independent of the ECEF path under test).
    fn radii(lat_deg: f64) -> (f64, f64) {
        let s2 = lat_deg.to_radians().sin().powi(2);
        let w = (1.0 - WGS84_E2 * s2).sqrt();
        (WGS84_A * (1.0 - WGS84_E2) / w.powi(3), WGS84_A / w)
    }

    #[test]
    fn one_kilometre_north_and_east_at_47_degrees() {
        let origin = Geodetic {
            latitude_deg: 47.0,
            longitude_deg: 8.0,
            altitude_m: 400.0,
        };
        // The origin is 400 m up: the arcs it sees have radii 400 m longer.
        let (m, n) = radii(47.0);
        let (m, n) = (m + 400.0, n + 400.0);
        // The tangent plane leaves the curved surface: 1 km out it is d^2 / 2R above it.
        let north = enu_to_geodetic(&origin, [0.0, 1000.0, 0.0]);
        let dlat = (1000.0 / m).to_degrees();
        assert!((north.latitude_deg - 47.0 - dlat).abs() < 1e-7, "{north:?}");
        assert!((north.longitude_deg - 8.0).abs() < 1e-12, "{north:?}");
        assert!(
            (north.altitude_m - 400.0 - 1e6 / (2.0 * m)).abs() < 2e-3,
            "{north:?}"
        );
        // The published lengths of a degree at 47 deg: 111.171 km of latitude, 76.056 km of
        // longitude.
        assert!(
            (1000.0 / dlat - 111_170.8 * m / (m - 400.0)).abs() < 1.0,
            "{dlat}"
        );

        let east = enu_to_geodetic(&origin, [1000.0, 0.0, 0.0]);
        let dlon = (1000.0 / (n * 47f64.to_radians().cos())).to_degrees();
        assert!((east.longitude_deg - 8.0 - dlon).abs() < 1e-7, "{east:?}");
        assert!(
            (1000.0 / dlon - 76_056.0 * n / (n - 400.0)).abs() < 1.0,
            "{dlon}"
        );
        assert!(
            (east.altitude_m - 400.0 - 1e6 / (2.0 * n)).abs() < 2e-3,
            "{east:?}"
        );
        // A point east on the tangent plane lies slightly toward the equator.
        assert!(
            east.latitude_deg < 47.0 && east.latitude_deg > 47.0 - 1e-5,
            "{east:?}"
        );

        let p = Geodetic {
            latitude_deg: 47.0 + dlat,
            longitude_deg: 8.0,
            altitude_m: 400.0,
        };
        let enu = geodetic_to_enu(&origin, &p);
        assert!(
            (enu[1] - 1000.0).abs() < 1e-2 && enu[0].abs() < 1e-9,
            "{enu:?}"
        );
        assert!((enu[2] + 1e6 / (2.0 * m)).abs() < 2e-3, "{enu:?}");
    }

    #[test]
    fn altitude_is_up() {
        let above = Geodetic {
            altitude_m: ZURICH.altitude_m + 100.0,
            ..ZURICH
        };
        let enu = geodetic_to_enu(&ZURICH, &above);
        assert!(close(enu, [0.0, 0.0, 100.0], 1e-8), "{enu:?}");
        let g = enu_to_geodetic(&ZURICH, [0.0, 0.0, -30.0]);
        assert!((g.altitude_m - 458.0).abs() < 1e-8, "{g:?}");
        assert!(
            (g.latitude_deg - ZURICH.latitude_deg).abs() < 1e-12,
            "{g:?}"
        );
    }
}
