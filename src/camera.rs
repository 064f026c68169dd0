//! Camera viewpoints, 7-D poses and 7-D relative actions (docs/design.md, "Conventions").
//!
//! * A [`Viewpoint`] is azimuth, elevation (degrees) and radius: a camera on a sphere around the
//!   origin, looking at the origin with +Y up.
//! * A [`Pose`] is the camera's position `x, y, z` and its camera-to-world rotation as a unit
//!   quaternion `x, y, z, w` (glam's order), sign-canonical (`w >= 0`).
//! * An [`Action`] is the move from one pose to the next, expressed in the current camera's frame:
//!   the next camera's position relative to the current one, and the relative rotation.
//!
//! The camera looks down its local −Z axis with local +Y up (the usual right-handed view space), so
//! the identity orientation at position `(0, 0, r)` looks at the origin from +Z.

use glam::{Mat4, Quat, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Vertical field of view of every rendered view, in degrees.
///
/// With the default radius range below, a normalised mesh (bounding-box diagonal 1, so it fits in a
/// sphere of radius 0.5) is never clipped: `0.5 / sin(20°) ≈ 1.46 < 1.5`.
pub const FIELD_OF_VIEW_DEG: f32 = 40.0;

/// Near clipping plane distance of the projection.
pub const NEAR_PLANE: f32 = 0.05;

/// Far clipping plane distance of the projection.
pub const FAR_PLANE: f32 = 10.0;

/// The largest |elevation| the sampler may draw, in degrees: the camera never looks straight down
/// the pole, where azimuth stops meaning anything.
pub const MAX_ABS_ELEVATION_DEG: f32 = 85.0;

/// Default camera distance from the origin, the middle of [`ViewpointRanges::default`]'s range.
pub const DEFAULT_RADIUS: f32 = 1.6;

/// The farthest a camera may be from the origin: beyond it the far plane would cut into the
/// normalised object (which reaches 0.5 from the origin).
pub const MAX_RADIUS: f32 = FAR_PLANE - 0.5;

/// A camera on a sphere around the origin: azimuth and elevation in degrees, radius in world units.
///
/// Azimuth 0 with elevation 0 puts the camera on +Z; positive azimuth turns it towards +X; positive
/// elevation raises it towards +Y.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Viewpoint {
    /// Rotation about +Y, degrees.
    pub azimuth: f32,
    /// Angle above the XZ plane, degrees, in `[-90, 90]`.
    pub elevation: f32,
    /// Distance of the camera from the origin.
    pub radius: f32,
}

impl Viewpoint {
    /// Builds a viewpoint, checking that every number is finite, the elevation is within ±90° and
    /// the radius is positive.
    pub fn new(azimuth: f32, elevation: f32, radius: f32) -> Result<Self, CameraError> {
        if !azimuth.is_finite() || !elevation.is_finite() || !radius.is_finite() {
            return Err(CameraError::NotFinite {
                what: "viewpoint",
                values: vec![azimuth, elevation, radius],
            });
        }
        if elevation.abs() > 90.0 {
            return Err(CameraError::OutOfRange {
                what: "elevation",
                value: elevation,
                expected: "between -90 and 90 degrees",
            });
        }
        if radius <= NEAR_PLANE || radius > MAX_RADIUS {
            return Err(CameraError::OutOfRange {
                what: "radius",
                value: radius,
                expected: "greater than the near plane distance 0.05 and at most 9.5",
            });
        }
        Ok(Self {
            azimuth,
            elevation,
            radius,
        })
    }

    /// The camera pose of this viewpoint.
    ///
    /// The orientation is `Ry(azimuth) · Rx(−elevation)`, built from the angles directly rather than
    /// from a look-at, so it is well defined at the poles too.
    pub fn pose(&self) -> Pose {
        let rotation = Quat::from_rotation_y(self.azimuth.to_radians())
            * Quat::from_rotation_x(-self.elevation.to_radians());
        let position = rotation * Vec3::new(0.0, 0.0, self.radius);
        Pose::new(position, rotation)
    }
}

/// The ranges a [`ViewpointSampler`] draws from (degrees and world units).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ViewpointRanges {
    /// Azimuth range `[min, max]`, degrees.
    pub azimuth: [f32; 2],
    /// Elevation range `[min, max]`, degrees, within ±[`MAX_ABS_ELEVATION_DEG`].
    pub elevation: [f32; 2],
    /// Radius range `[min, max]`.
    pub radius: [f32; 2],
}

impl Default for ViewpointRanges {
    fn default() -> Self {
        Self {
            azimuth: [-180.0, 180.0],
            elevation: [-15.0, 75.0],
            radius: [1.5, 1.7],
        }
    }
}

impl ViewpointRanges {
    /// Checks that each range is finite, ordered (`min <= max`), that elevations stay within
    /// ±[`MAX_ABS_ELEVATION_DEG`] and that radii are beyond the near plane.
    pub fn validate(&self) -> Result<(), CameraError> {
        for (what, [lo, hi]) in [
            ("azimuth range", self.azimuth),
            ("elevation range", self.elevation),
            ("radius range", self.radius),
        ] {
            if !lo.is_finite() || !hi.is_finite() {
                return Err(CameraError::NotFinite {
                    what,
                    values: vec![lo, hi],
                });
            }
            if lo > hi {
                return Err(CameraError::OutOfRange {
                    what,
                    value: lo,
                    expected: "a minimum no larger than the maximum",
                });
            }
        }
        let [lo, hi] = self.elevation;
        if lo < -MAX_ABS_ELEVATION_DEG || hi > MAX_ABS_ELEVATION_DEG {
            return Err(CameraError::OutOfRange {
                what: "elevation range",
                value: if lo < -MAX_ABS_ELEVATION_DEG { lo } else { hi },
                expected: "within ±85 degrees (the camera must not look straight down the pole)",
            });
        }
        if self.radius[0] <= NEAR_PLANE || self.radius[1] > MAX_RADIUS {
            return Err(CameraError::OutOfRange {
                what: "radius range",
                value: if self.radius[0] <= NEAR_PLANE {
                    self.radius[0]
                } else {
                    self.radius[1]
                },
                expected: "radii greater than the near plane distance 0.05 and at most 9.5",
            });
        }
        Ok(())
    }
}

/// A seeded sampler of viewpoints, uniform in azimuth, elevation and radius within its ranges.
///
/// The same seed and ranges give the same sequence on every machine (ChaCha8).
#[derive(Debug, Clone)]
pub struct ViewpointSampler {
    ranges: ViewpointRanges,
    rng: ChaCha8Rng,
}

impl ViewpointSampler {
    /// A sampler over `ranges`, seeded with `seed`; fails if the ranges are invalid.
    pub fn new(ranges: ViewpointRanges, seed: u64) -> Result<Self, CameraError> {
        ranges.validate()?;
        Ok(Self {
            ranges,
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    /// Draws the next viewpoint.
    pub fn sample(&mut self) -> Viewpoint {
        let r = &self.ranges;
        let mut draw = |[lo, hi]: [f32; 2]| {
            if lo == hi {
                lo
            } else {
                self.rng.random_range(lo..=hi)
            }
        };
        Viewpoint {
            azimuth: draw(r.azimuth),
            elevation: draw(r.elevation),
            radius: draw(r.radius),
        }
    }

    /// Draws `count` viewpoints.
    pub fn sample_many(&mut self, count: usize) -> Vec<Viewpoint> {
        (0..count).map(|_| self.sample()).collect()
    }
}

/// Length of the 7-D pose and action vectors (`x, y, z, qx, qy, qz, qw`).
pub const POSE_LEN: usize = 7;

/// A camera pose: position and camera-to-world rotation (the 7-D layout of docs/design.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Camera position in world space.
    pub position: Vec3,
    /// Camera-to-world rotation, unit length, `w >= 0`.
    pub rotation: Quat,
}

impl Pose {
    /// A pose from a position and a rotation; the rotation is normalised and made sign-canonical.
    pub fn new(position: Vec3, rotation: Quat) -> Self {
        Self {
            position,
            rotation: canonical(rotation),
        }
    }

    /// Reads a pose from its 7-D layout `[x, y, z, qx, qy, qz, qw]`, rejecting non-finite numbers and
    /// a zero quaternion.
    pub fn from_array(values: [f32; 7]) -> Result<Self, CameraError> {
        if values.iter().any(|v| !v.is_finite()) {
            return Err(CameraError::NotFinite {
                what: "pose",
                values: values.to_vec(),
            });
        }
        let rotation = Quat::from_xyzw(values[3], values[4], values[5], values[6]);
        if rotation.length_squared() < 1e-12 {
            return Err(CameraError::OutOfRange {
                what: "pose quaternion length",
                value: rotation.length(),
                expected: "a non-zero quaternion",
            });
        }
        Ok(Self::new(
            Vec3::new(values[0], values[1], values[2]),
            rotation,
        ))
    }

    /// The 7-D layout `[x, y, z, qx, qy, qz, qw]`.
    pub fn to_array(&self) -> [f32; 7] {
        let p = self.position;
        let q = self.rotation;
        [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
    }

    /// The world-to-camera (view) matrix. The rotation is normalised first, so a pose whose
    /// public fields were set by hand still gives a rigid view.
    pub fn view_matrix(&self) -> Mat4 {
        Mat4::from_rotation_translation(self.rotation.normalize(), self.position).inverse()
    }

    /// The relative action that moves the camera from `self` to `next`, in `self`'s frame.
    pub fn action_to(&self, next: &Pose) -> Action {
        let inverse = self.rotation.inverse();
        Action {
            translation: inverse * (next.position - self.position),
            rotation: canonical(inverse * next.rotation),
        }
    }

    /// The pose reached by applying `action` to `self`: the inverse of [`Pose::action_to`].
    pub fn apply(&self, action: &Action) -> Pose {
        Pose::new(
            self.position + self.rotation * action.translation,
            self.rotation * action.rotation,
        )
    }

    /// Whether two poses are the same within `tolerance`: positions on every component, and
    /// rotations up to sign (`q` and `−q` are one rotation), as `1 − |q·p| <= tolerance`.
    pub fn approx_eq(&self, other: &Pose, tolerance: f32) -> bool {
        let alignment = self
            .rotation
            .normalize()
            .dot(other.rotation.normalize())
            .abs();
        self.position.abs_diff_eq(other.position, tolerance) && 1.0 - alignment <= tolerance
    }
}

/// The camera's move from one pose to the next, in the current camera's frame (7-D, same layout as
/// [`Pose`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Action {
    /// The next camera's position in the current camera's frame.
    pub translation: Vec3,
    /// The next camera's rotation relative to the current one, unit length, `w >= 0`.
    pub rotation: Quat,
}

impl Action {
    /// Reads an action from its 7-D layout `[x, y, z, qx, qy, qz, qw]`, with the checks of
    /// [`Pose::from_array`]; the rotation is normalised and made sign-canonical.
    pub fn from_array(values: [f32; 7]) -> Result<Self, CameraError> {
        let as_pose = Pose::from_array(values)?;
        Ok(Self {
            translation: as_pose.position,
            rotation: as_pose.rotation,
        })
    }

    /// The 7-D layout `[x, y, z, qx, qy, qz, qw]` the transition models take.
    pub fn to_array(&self) -> [f32; 7] {
        let t = self.translation;
        let q = self.rotation;
        [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
    }
}

/// The perspective projection shared by every view: [`FIELD_OF_VIEW_DEG`], square aspect, depth in
/// `[0, 1]` as wgpu expects.
pub fn projection_matrix() -> Mat4 {
    Mat4::perspective_rh(FIELD_OF_VIEW_DEG.to_radians(), 1.0, NEAR_PLANE, FAR_PLANE)
}

/// Normalises `q` and flips its sign so that `w >= 0` (for `w == 0`, the first non-zero of
/// `x, y, z` is made positive), so that each rotation has exactly one 7-D encoding.
pub fn canonical(q: Quat) -> Quat {
    let q = q.normalize();
    let first_nonzero = [q.w, q.x, q.y, q.z]
        .into_iter()
        .find(|v| *v != 0.0)
        .unwrap_or(1.0);
    if first_nonzero < 0.0 { -q } else { q }
}

/// What was wrong with a camera input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// A value was NaN or infinite.
    #[error("{what} has a non-finite value in {values:?}; expected finite numbers")]
    NotFinite {
        /// What the values describe.
        what: &'static str,
        /// The values given.
        values: Vec<f32>,
    },
    /// A value was outside its allowed range.
    #[error("{what} {value} is out of range; expected {expected}")]
    OutOfRange {
        /// What the value describes.
        what: &'static str,
        /// The value given.
        value: f32,
        /// What is allowed.
        expected: &'static str,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sampler_poses(seed: u64, n: usize) -> Vec<Pose> {
        let mut sampler = ViewpointSampler::new(ViewpointRanges::default(), seed).unwrap();
        sampler.sample_many(n).iter().map(Viewpoint::pose).collect()
    }

    #[test]
    fn front_viewpoint_is_on_positive_z_with_identity_rotation() {
        let pose = Viewpoint::new(0.0, 0.0, 2.0).unwrap().pose();
        assert!(pose.position.abs_diff_eq(Vec3::new(0.0, 0.0, 2.0), 1e-6));
        assert!(pose.rotation.abs_diff_eq(Quat::IDENTITY, 1e-6));
    }

    #[test]
    fn viewpoint_position_matches_spherical_coordinates() {
        let (az, el, r) = (30.0_f32, 40.0_f32, 1.7_f32);
        let pose = Viewpoint::new(az, el, r).unwrap().pose();
        let expected = r * Vec3::new(
            el.to_radians().cos() * az.to_radians().sin(),
            el.to_radians().sin(),
            el.to_radians().cos() * az.to_radians().cos(),
        );
        assert!(pose.position.abs_diff_eq(expected, 1e-5));
    }

    #[test]
    fn camera_looks_at_origin_from_every_viewpoint_including_poles() {
        for (az, el) in [
            (0.0, 0.0),
            (123.0, 45.0),
            (-70.0, -30.0),
            (10.0, 90.0),
            (0.0, -90.0),
        ] {
            let pose = Viewpoint::new(az, el, 1.6).unwrap().pose();
            let origin_in_view = pose.view_matrix().transform_point3(Vec3::ZERO);
            assert!(
                origin_in_view.abs_diff_eq(Vec3::new(0.0, 0.0, -1.6), 1e-5),
                "az {az} el {el}: origin at {origin_in_view} in view space"
            );
            // The camera's up vector never points below the horizon: +Y stays "up".
            let up = pose.rotation * Vec3::Y;
            assert!(up.y >= -1e-6, "az {az} el {el}: up {up}");
        }
    }

    #[test]
    fn apply_inverts_relative_action() {
        let poses = sampler_poses(7, 40);
        for pair in poses.windows(2) {
            let (p, q) = (pair[0], pair[1]);
            let reached = p.apply(&p.action_to(&q));
            assert!(reached.approx_eq(&q, 1e-5), "{reached:?} != {q:?}");
        }
    }

    #[test]
    fn action_is_expressed_in_the_current_camera_frame() {
        // Moving a quarter turn around the object looks the same from wherever it starts: the
        // next camera sits at (r, 0, −r) in the current camera's frame, turned 90° about its +Y.
        let r = 1.6;
        let half = std::f32::consts::FRAC_1_SQRT_2;
        let expected = [r, 0.0, -r, 0.0, half, 0.0, half];
        for start in [0.0_f32, 90.0, -135.0] {
            let p = Viewpoint::new(start, 0.0, r).unwrap().pose();
            let q = Viewpoint::new(start + 90.0, 0.0, r).unwrap().pose();
            let action = p.action_to(&q).to_array();
            for (a, e) in action.iter().zip(expected) {
                assert!((a - e).abs() < 1e-5, "from {start}°: {action:?}");
            }
        }
    }

    #[test]
    fn approx_eq_treats_q_and_minus_q_as_one_rotation() {
        // Azimuths just either side of 180° have quaternions near w = 0 with opposite signs.
        let a = Viewpoint::new(179.999, 0.0, 1.6).unwrap().pose();
        let b = Viewpoint::new(-179.999, 0.0, 1.6).unwrap().pose();
        assert!(a.approx_eq(&b, 1e-4));
        let c = Viewpoint::new(170.0, 0.0, 1.6).unwrap().pose();
        assert!(!a.approx_eq(&c, 1e-4));
    }

    #[test]
    fn action_to_self_is_identity() {
        let p = Viewpoint::new(50.0, 20.0, 1.6).unwrap().pose();
        let action = p.action_to(&p);
        assert_eq!(action.to_array(), [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn quaternions_are_sign_canonical() {
        for pose in sampler_poses(3, 200) {
            assert!(pose.rotation.w >= 0.0);
            assert!((pose.rotation.length() - 1.0).abs() < 1e-5);
        }
        let q = Quat::from_xyzw(0.1, -0.2, 0.3, -0.9);
        assert_eq!(canonical(q), canonical(-q));
        assert!(canonical(q).w > 0.0);
        // w == 0: the first non-zero component decides the sign.
        let half_turn = Quat::from_xyzw(-1.0, 0.0, 0.0, 0.0);
        assert_eq!(canonical(half_turn), Quat::from_xyzw(1.0, 0.0, 0.0, 0.0));
    }

    #[test]
    fn pose_array_round_trip_and_rejects_bad_input() {
        let pose = Viewpoint::new(-120.0, 10.0, 1.5).unwrap().pose();
        let back = Pose::from_array(pose.to_array()).unwrap();
        assert!(back.approx_eq(&pose, 1e-6));
        assert!(Pose::from_array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, f32::NAN]).is_err());
        let zero = Pose::from_array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]).unwrap_err();
        assert!(zero.to_string().contains("non-zero quaternion"), "{zero}");
    }

    #[test]
    fn sampler_is_seeded_and_stays_in_range() {
        let ranges = ViewpointRanges::default();
        let mut a = ViewpointSampler::new(ranges, 11).unwrap();
        let mut b = ViewpointSampler::new(ranges, 11).unwrap();
        let mut c = ViewpointSampler::new(ranges, 12).unwrap();
        let (va, vb, vc) = (a.sample_many(100), b.sample_many(100), c.sample_many(100));
        assert_eq!(va, vb);
        assert_ne!(va, vc);
        for v in va {
            assert!((-180.0..=180.0).contains(&v.azimuth));
            assert!((-15.0..=75.0).contains(&v.elevation));
            assert!((1.5..=1.7).contains(&v.radius));
        }
    }

    #[test]
    fn invalid_ranges_and_viewpoints_are_errors() {
        let pole = ViewpointRanges {
            elevation: [0.0, 90.0],
            ..ViewpointRanges::default()
        };
        let err = ViewpointSampler::new(pole, 0).unwrap_err();
        assert!(err.to_string().contains("elevation range"), "{err}");
        let reversed = ViewpointRanges {
            radius: [2.0, 1.0],
            ..ViewpointRanges::default()
        };
        assert!(ViewpointSampler::new(reversed, 0).is_err());
        assert!(Viewpoint::new(0.0, 95.0, 1.6).is_err());
        assert!(Viewpoint::new(f32::NAN, 0.0, 1.6).is_err());
        assert!(Viewpoint::new(0.0, 0.0, 0.0).is_err());
        let far = Viewpoint::new(0.0, 0.0, 20.0).unwrap_err();
        assert!(far.to_string().contains("at most 9.5"), "{far}");
    }

    #[test]
    fn default_radius_never_clips_a_normalised_mesh() {
        // A normalised mesh (bounding-box diagonal 1, centred) fits in the sphere of radius 0.5
        // about the origin. Seen through the real view and projection from the nearest cameras the
        // default ranges allow, every point of that sphere lands inside the frame and between the
        // clipping planes.
        let ranges = ViewpointRanges::default();
        let nearest = ViewpointRanges {
            radius: [ranges.radius[0]; 2],
            ..ranges
        };
        let mut viewpoints = ViewpointSampler::new(nearest, 1).unwrap().sample_many(20);
        for azimuth in [-180.0, -45.0, 0.0, 90.0] {
            for elevation in ranges.elevation {
                viewpoints.push(Viewpoint::new(azimuth, elevation, ranges.radius[0]).unwrap());
            }
        }
        let projection = projection_matrix();
        let mut widest = 0.0_f32;
        for viewpoint in viewpoints {
            let to_clip = projection * viewpoint.pose().view_matrix();
            for i in 0..=32 {
                let polar = std::f32::consts::PI * i as f32 / 32.0;
                for j in 0..64 {
                    let around = std::f32::consts::TAU * j as f32 / 64.0;
                    let point = 0.5
                        * Vec3::new(
                            polar.sin() * around.cos(),
                            polar.cos(),
                            polar.sin() * around.sin(),
                        );
                    let ndc = to_clip.project_point3(point);
                    widest = widest.max(ndc.x.abs()).max(ndc.y.abs());
                    assert!(
                        ndc.x.abs() < 1.0 && ndc.y.abs() < 1.0 && (0.0..1.0).contains(&ndc.z),
                        "{viewpoint:?}: {point} projects to {ndc}"
                    );
                }
            }
        }
        // The margin is thin (the sphere spans about 97% of the frame from the nearest cameras):
        // the check is not passing for a projection far wider than the one documented.
        assert!(widest > 0.9, "{widest}");
    }
}
