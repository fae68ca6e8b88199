//! The pose in the route's frame (x east, y north, z up, yaw clockwise from north) from the
//! autopilot's estimate: LOCAL_POSITION_NED (whose origin is the EKF origin, set to the
//! route's origin) or GLOBAL_POSITION_INT converted from a named geodetic origin.

use skylane_core::{wrap_angle, Pose};

/// WGS-84 equatorial radius, metres: the local tangent-plane conversion's scale.
pub const EARTH_RADIUS_M: f64 = 6_378_137.0;

/// Where the route's frame is on the Earth: the geodetic point of its (0, 0, 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeoOrigin {
    /// Latitude, degrees.
    pub lat_deg: f64,
    /// Longitude, degrees.
    pub lon_deg: f64,
    /// Altitude above mean sea level, metres.
    pub alt_m: f64,
}

/// Errors of an origin given on the command line.
#[derive(Debug, thiserror::Error)]
#[error("origin {0:?}: expected LAT,LON,ALT (degrees, degrees, metres above sea level)")]
pub struct OriginError(pub String);

impl std::str::FromStr for GeoOrigin {
    type Err = OriginError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let v: Vec<f64> = s
            .split(',')
            .map(|p| p.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| OriginError(s.to_string()))?;
        match v.as_slice() {
            [lat, lon, alt]
                if lat.is_finite()
                    && lon.is_finite()
                    && alt.is_finite()
                    && lat.abs() <= 90.0
                    && lon.abs() <= 180.0 =>
            {
                Ok(Self {
                    lat_deg: *lat,
                    lon_deg: *lon,
                    alt_m: *alt,
                })
            }
            _ => Err(OriginError(s.to_string())),
        }
    }
}

impl GeoOrigin {
    /// East, north, up of a geodetic point, metres (equirectangular tangent plane: exact to
    /// millimetres over a route's few hundred metres).
    pub fn to_enu(&self, lat_deg: f64, lon_deg: f64, alt_m: f64) -> (f64, f64, f64) {
        let k = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;
        let east = (lon_deg - self.lon_deg) * k * self.lat_deg.to_radians().cos();
        let north = (lat_deg - self.lat_deg) * k;
        (east, north, alt_m - self.alt_m)
    }

    /// The geodetic point of east, north, up metres (the inverse of [`GeoOrigin::to_enu`]).
    pub fn from_enu(&self, east: f64, north: f64, up: f64) -> (f64, f64, f64) {
        let k = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;
        let lat = self.lat_deg + north / k;
        let lon = self.lon_deg + east / (k * self.lat_deg.to_radians().cos());
        (lat, lon, self.alt_m + up)
    }
}

/// Which of the autopilot's estimates is the pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoseSource {
    /// LOCAL_POSITION_NED + ATTITUDE: the EKF origin is the route's origin.
    LocalNed,
    /// GLOBAL_POSITION_INT (+ its heading) converted from this origin.
    Global(GeoOrigin),
}

/// The route-frame pose of a NED position and a yaw (radians, clockwise from north).
pub fn pose_from_ned(north: f64, east: f64, down: f64, yaw: f64) -> Pose {
    Pose::new(east, north, -down, wrap_angle(yaw))
}

/// The route-frame pose of GLOBAL_POSITION_INT's fields (1e-7 degrees, millimetres above
/// sea level, heading in centidegrees) from `origin`.
pub fn pose_from_global(
    origin: &GeoOrigin,
    lat_e7: i32,
    lon_e7: i32,
    alt_mm: i32,
    hdg_cdeg: u16,
) -> Pose {
    let (e, n, u) = origin.to_enu(
        f64::from(lat_e7) * 1e-7,
        f64::from(lon_e7) * 1e-7,
        f64::from(alt_mm) * 1e-3,
    );
    Pose::new(
        e,
        n,
        u,
        wrap_angle((f64::from(hdg_cdeg) / 100.0).to_radians()),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ned_is_the_route_frame_turned() {
        let p = pose_from_ned(10.0, -3.0, -25.0, 0.5);
        assert_eq!((p.x, p.y, p.z), (-3.0, 10.0, 25.0));
        assert!((p.yaw - 0.5).abs() < 1e-12);
    }

    #[test]
    fn global_round_trips_through_the_origin() {
        let o: GeoOrigin = "47.397742,8.545594,488".parse().expect("origin");
        let (lat, lon, alt) = o.from_enu(120.0, -45.0, 30.0);
        let p = pose_from_global(
            &o,
            (lat * 1e7).round() as i32,
            (lon * 1e7).round() as i32,
            (alt * 1e3).round() as i32,
            9000,
        );
        // 1e-7 degrees is about 1 cm.
        assert!((p.x - 120.0).abs() < 0.02, "{p:?}");
        assert!((p.y + 45.0).abs() < 0.02, "{p:?}");
        assert!((p.z - 30.0).abs() < 0.002, "{p:?}");
        assert!((p.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    }

    #[test]
    fn bad_origins_are_refused() {
        for s in ["", "1,2", "91,0,0", "a,b,c", "1,2,3,4", "0,0,nan"] {
            assert!(s.parse::<GeoOrigin>().is_err(), "{s}");
        }
    }
}
