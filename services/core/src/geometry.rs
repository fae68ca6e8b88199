//! Poses and headings on `nalgebra`, with the paper's heading convention.
//!
//! World frame: x east, y north, z up, metres. A heading (yaw) is the angle from the +y
//! axis, growing clockwise (towards +x), as the paper measures "the angle between the
//! y-axis and the vector connecting the current drone position and the next waypoint".

use nalgebra::{Point2, Point3, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let r = a.rem_euclid(TAU);
    if r > PI {
        r - TAU
    } else {
        r
    }
}

/// The heading (from +y, clockwise) of the direction from `from` to `to`.
/// Zero when the points coincide.
pub fn bearing(from: &Point2<f64>, to: &Point2<f64>) -> f64 {
    let d = to - from;
    d.x.atan2(d.y)
}

/// The unit vector a drone with heading `yaw` moves along.
pub fn heading_vector(yaw: f64) -> Vector2<f64> {
    Vector2::new(yaw.sin(), yaw.cos())
}

/// A drone pose: position in metres and heading (see the module doc for the convention).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// East, metres.
    pub x: f64,
    /// North, metres.
    pub y: f64,
    /// Up, metres.
    pub z: f64,
    /// Heading from +y, clockwise, radians in (-π, π].
    pub yaw: f64,
}

impl Pose {
    /// A pose from its parts; the yaw is wrapped.
    pub fn new(x: f64, y: f64, z: f64, yaw: f64) -> Self {
        Self {
            x,
            y,
            z,
            yaw: wrap_angle(yaw),
        }
    }

    /// The horizontal position.
    pub fn xy(&self) -> Point2<f64> {
        Point2::new(self.x, self.y)
    }

    /// The position in 3D.
    pub fn position(&self) -> Point3<f64> {
        Point3::new(self.x, self.y, self.z)
    }

    /// The unit forward vector in the horizontal plane.
    pub fn forward(&self) -> Vector2<f64> {
        heading_vector(self.yaw)
    }

    /// The orientation as a quaternion about +z in the usual right-handed sense (the body
    /// x-axis points along the heading), for Foxglove's `PoseInFrame`.
    pub fn orientation(&self) -> UnitQuaternion<f64> {
        // Counter-clockwise angle of the forward vector from +x.
        let ccw_from_x = std::f64::consts::FRAC_PI_2 - self.yaw;
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), ccw_from_x)
    }

    /// Every component is finite.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite() && self.yaw.is_finite()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn wrap_is_half_open() {
        assert_relative_eq!(wrap_angle(PI), PI);
        assert_relative_eq!(wrap_angle(-PI), PI);
        assert_relative_eq!(wrap_angle(3.0 * PI), PI);
        assert_relative_eq!(wrap_angle(0.5), 0.5);
        assert_relative_eq!(wrap_angle(-0.5 - TAU), -0.5, epsilon = 1e-12);
    }

    #[test]
    fn bearing_is_from_y_clockwise() {
        let o = Point2::origin();
        assert_relative_eq!(bearing(&o, &Point2::new(0.0, 1.0)), 0.0);
        assert_relative_eq!(bearing(&o, &Point2::new(1.0, 0.0)), PI / 2.0);
        assert_relative_eq!(bearing(&o, &Point2::new(-1.0, 0.0)), -PI / 2.0);
        let v = heading_vector(bearing(&o, &Point2::new(3.0, 4.0)));
        assert_relative_eq!(v.x, 0.6, epsilon = 1e-12);
        assert_relative_eq!(v.y, 0.8, epsilon = 1e-12);
    }

    #[test]
    fn orientation_points_body_x_along_heading() {
        let p = Pose::new(0.0, 0.0, 5.0, 0.3);
        let fwd = p.orientation() * Vector3::x();
        assert_relative_eq!(fwd.x, p.forward().x, epsilon = 1e-12);
        assert_relative_eq!(fwd.y, p.forward().y, epsilon = 1e-12);
    }
}
