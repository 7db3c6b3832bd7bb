//! Where a pixel looks: the pinhole camera with radial-tangential distortion, mounted on the
//! vehicle, posed in the map frame, its rays met with the ground plane z = 0.
//!
//! Frames. Map: x east, y north, z up (the config's frame). Vehicle body: forward, right, down,
//! posed by heading (yaw, clockwise from north), pitch (nose up) and roll (right wing down), the
//! autopilot's Z-Y-X angles. Camera: OpenCV's x right, y down, z along the optical axis; mounted
//! nadir with the image top towards the nose, then turned by `camera.mount_rpy_deg`.

use nalgebra::{Matrix3, Rotation3, Vector3};
use terrain_config::{CameraConfig, Distortion, Intrinsics};

/// Where the vehicle was when it took an image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose {
    pub x_m: f64,
    pub y_m: f64,
    /// Above the ground plane.
    pub altitude_m: f64,
    pub yaw_deg: f64,
    pub roll_deg: f64,
    pub pitch_deg: f64,
}

impl CameraPose {
    /// Level, heading north.
    pub fn nadir(x_m: f64, y_m: f64, altitude_m: f64) -> Self {
        Self {
            x_m,
            y_m,
            altitude_m,
            yaw_deg: 0.0,
            roll_deg: 0.0,
            pitch_deg: 0.0,
        }
    }
}

/// Iterations of the undistortion fixed point; a pixel that has not converged by then has no ray.
const UNDISTORT_ITERATIONS: usize = 40;
/// How close (pixels) the undistorted ray must map back to its pixel.
const UNDISTORT_TOLERANCE_PX: f64 = 1e-6;

/// The camera with every pixel's ray computed once: undistortion is iterative and the same for
/// every image.
#[derive(Debug, Clone)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    /// Camera axes in body axes.
    body_from_camera: Matrix3<f64>,
    /// Undistorted normalised coordinates (x / z, y / z) of each pixel centre, row-major; NaN
    /// where the distortion model does not invert.
    rays: Vec<[f32; 2]>,
    /// Largest squared normalised radius of any pixel's ray: beyond it the distortion
    /// polynomial may fold back into the image, so points there are not in view.
    max_r2: f64,
}

impl Camera {
    pub fn new(intrinsics: Intrinsics, mount_rpy_deg: [f64; 3]) -> Self {
        let [r, p, y] = mount_rpy_deg.map(f64::to_radians);
        // Nadir: image right = body right, image down = body backward, optical axis = body down.
        let nadir = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        let body_from_camera = Rotation3::from_euler_angles(r, p, y).into_inner() * nadir;
        let (w, h) = (intrinsics.width_px as usize, intrinsics.height_px as usize);
        let mut rays = Vec::with_capacity(w * h);
        let mut max_r2: f64 = 0.0;
        for v in 0..h {
            for u in 0..w {
                match undistort(&intrinsics, u as f64, v as f64) {
                    Some((x, y)) => {
                        max_r2 = max_r2.max(x * x + y * y);
                        rays.push([x as f32, y as f32]);
                    }
                    None => rays.push([f32::NAN; 2]),
                }
            }
        }
        Self {
            intrinsics,
            body_from_camera,
            rays,
            max_r2,
        }
    }

    /// The camera of a config; None without intrinsics (the config's validation refuses that).
    pub fn from_config(c: &CameraConfig) -> Option<Self> {
        Some(Self::new(c.intrinsics()?, c.mount_rpy_deg))
    }

    pub fn width(&self) -> usize {
        self.intrinsics.width_px as usize
    }

    pub fn height(&self) -> usize {
        self.intrinsics.height_px as usize
    }

    /// Map axes from camera axes at this pose.
    fn map_from_camera(&self, pose: &CameraPose) -> Matrix3<f64> {
        let ned_from_body = Rotation3::from_euler_angles(
            pose.roll_deg.to_radians(),
            pose.pitch_deg.to_radians(),
            pose.yaw_deg.to_radians(),
        )
        .into_inner();
        // North-east-down to east-north-up.
        let enu_from_ned = Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0);
        enu_from_ned * ned_from_body * self.body_from_camera
    }

    /// Calls `f(pixel, x, y)` with the ground point of every pixel whose ray meets the ground.
    pub fn for_each_ground_point(&self, pose: &CameraPose, mut f: impl FnMut(usize, f64, f64)) {
        let r = self.map_from_camera(pose);
        let h = pose.altitude_m;
        for (i, ray) in self.rays.iter().enumerate() {
            if ray[0].is_nan() {
                continue;
            }
            let d = r * Vector3::new(ray[0] as f64, ray[1] as f64, 1.0);
            // Rays at or above the horizon never reach the ground.
            if d.z >= -1e-9 {
                continue;
            }
            let t = h / -d.z;
            f(i, pose.x_m + t * d.x, pose.y_m + t * d.y);
        }
    }

    /// The pixel (u, v) a ground point (x, y) appears at, if it is in view.
    pub fn pixel_of(&self, pose: &CameraPose, x: f64, y: f64) -> Option<(f64, f64)> {
        let r = self.map_from_camera(pose);
        let p = r.transpose() * Vector3::new(x - pose.x_m, y - pose.y_m, -pose.altitude_m);
        if p.z <= 0.0 {
            return None;
        }
        let (nx, ny) = (p.x / p.z, p.y / p.z);
        if nx * nx + ny * ny > self.max_r2 {
            return None;
        }
        let (u, v) = distort(&self.intrinsics, nx, ny);
        let (w, h) = (self.width() as f64, self.height() as f64);
        (u >= -0.5 && u <= w - 0.5 && v >= -0.5 && v <= h - 0.5).then_some((u, v))
    }
}

/// Normalised distorted coordinates of undistorted (x, y) under OpenCV's model.
fn distort_normalised(d: &Distortion, x: f64, y: f64) -> (f64, f64) {
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3));
    (
        x * radial + 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x),
        y * radial + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y,
    )
}

/// Pixel of undistorted normalised (x, y).
pub fn distort(c: &Intrinsics, x: f64, y: f64) -> (f64, f64) {
    let (xd, yd) = distort_normalised(&c.distortion, x, y);
    (c.fx_px * xd + c.cx_px, c.fy_px * yd + c.cy_px)
}

/// Undistorted normalised coordinates of pixel (u, v), by fixed-point iteration; None where it
/// does not converge (far corners of a strongly distorted lens).
pub fn undistort(c: &Intrinsics, u: f64, v: f64) -> Option<(f64, f64)> {
    let xd = (u - c.cx_px) / c.fx_px;
    let yd = (v - c.cy_px) / c.fy_px;
    let d = &c.distortion;
    let (mut x, mut y) = (xd, yd);
    for _ in 0..UNDISTORT_ITERATIONS {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3));
        if radial <= 0.0 {
            return None;
        }
        let dx = 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
        let dy = d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
        x = (xd - dx) / radial;
        y = (yd - dy) / radial;
    }
    let (pu, pv) = distort(c, x, y);
    ((pu - u).hypot(pv - v) <= UNDISTORT_TOLERANCE_PX).then_some((x, y))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn intrinsics(d: Distortion) -> Intrinsics {
        Intrinsics {
            width_px: 64,
            height_px: 48,
            fx_px: 40.0,
            fy_px: 41.0,
            cx_px: 31.5,
            cy_px: 23.5,
            distortion: d,
        }
    }

    const LENS: Distortion = Distortion {
        k1: -0.25,
        k2: 0.08,
        p1: 0.001,
        p2: -0.0015,
        k3: 0.0,
    };

    #[test]
    fn undistortion_inverts_distortion() {
        let c = intrinsics(LENS);
        for (u, v) in [(0.0, 0.0), (63.0, 47.0), (10.3, 40.2), (31.5, 23.5)] {
            let (x, y) = undistort(&c, u, v).unwrap();
            let (pu, pv) = distort(&c, x, y);
            assert!((pu - u).abs() < 1e-6 && (pv - v).abs() < 1e-6, "{u} {v}");
        }
    }

    #[test]
    fn nadir_image_top_looks_north_and_right_looks_east() {
        let cam = Camera::new(intrinsics(Distortion::default()), [0.0; 3]);
        let pose = CameraPose::nadir(2.0, 3.0, 10.0);
        let mut top = (0.0, 0.0);
        let mut right = (0.0, 0.0);
        cam.for_each_ground_point(&pose, |i, x, y| {
            if i == 31 {
                top = (x, y); // row 0, the column next to the centre
            }
            if i == 24 * 64 - 1 {
                right = (x, y); // the last pixel of the row below the centre
            }
        });
        assert!(top.1 > 3.0 + 5.0 && (top.0 - 2.0).abs() < 0.2, "{top:?}");
        assert!(
            right.0 > 2.0 + 7.0 && (right.1 - 3.0).abs() < 0.2,
            "{right:?}"
        );
    }

    #[test]
    fn heading_east_turns_the_image_top_east() {
        let cam = Camera::new(intrinsics(Distortion::default()), [0.0; 3]);
        let pose = CameraPose {
            yaw_deg: 90.0,
            ..CameraPose::nadir(0.0, 0.0, 10.0)
        };
        let (u, v) = cam.pixel_of(&pose, 5.0, 0.0).unwrap();
        assert!((u - 31.5).abs() < 1e-9 && v < 23.5 - 10.0, "({u}, {v})");
    }

    #[test]
    fn pitching_the_nose_up_looks_ahead() {
        let cam = Camera::new(intrinsics(Distortion::default()), [0.0; 3]);
        let pose = CameraPose {
            pitch_deg: 10.0,
            ..CameraPose::nadir(0.0, 0.0, 10.0)
        };
        // The belly turns forward: the principal ray leans north by 10 degrees.
        let (u, v) = cam
            .pixel_of(&pose, 0.0, 10.0 * 10f64.to_radians().tan())
            .unwrap();
        assert!(
            (u - 31.5).abs() < 1e-9 && (v - 23.5).abs() < 1e-9,
            "({u}, {v})"
        );
        // Rolling right looks left (west).
        let pose = CameraPose {
            roll_deg: 10.0,
            ..CameraPose::nadir(0.0, 0.0, 10.0)
        };
        let (u, v) = cam
            .pixel_of(&pose, -10.0 * 10f64.to_radians().tan(), 0.0)
            .unwrap();
        assert!(
            (u - 31.5).abs() < 1e-9 && (v - 23.5).abs() < 1e-9,
            "({u}, {v})"
        );
    }

    #[test]
    fn every_ray_maps_back_to_its_pixel() {
        let cam = Camera::new(intrinsics(LENS), [3.0, -4.0, 20.0]);
        let pose = CameraPose {
            x_m: 1.0,
            y_m: -2.0,
            altitude_m: 12.0,
            yaw_deg: 37.0,
            roll_deg: 2.0,
            pitch_deg: -3.0,
        };
        let mut worst: f64 = 0.0;
        let mut seen = 0;
        cam.for_each_ground_point(&pose, |i, x, y| {
            let (u, v) = cam.pixel_of(&pose, x, y).unwrap();
            let (pu, pv) = ((i % 64) as f64, (i / 64) as f64);
            worst = worst.max((u - pu).hypot(v - pv));
            seen += 1;
        });
        assert_eq!(seen, 64 * 48);
        // The table holds rays in f32.
        assert!(worst < 1e-3, "{worst}");
    }
}
