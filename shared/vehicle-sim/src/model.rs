//! The vehicle: a point mass in the autopilot's local NED frame, driven by a position
//! controller with velocity and acceleration feed-forward, limited in speed and acceleration.

/// What the controller flies to: a position with the path's own velocity and acceleration
/// (zero for a hold).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    pub pos_ned: [f64; 3],
    pub vel_ned: [f64; 3],
    pub acc_ned: [f64; 3],
}

impl Target {
    /// Hold still at `pos_ned`.
    pub fn hold(pos_ned: [f64; 3]) -> Self {
        Self {
            pos_ned,
            vel_ned: [0.0; 3],
            acc_ned: [0.0; 3],
        }
    }

    /// The target `dt` seconds on, along its own velocity and acceleration: the autopilot keeps
    /// following the path between two setpoints instead of stepping from one to the next.
    pub fn propagated(&self, dt: f64) -> Self {
        let mut t = *self;
        for i in 0..3 {
            t.pos_ned[i] += self.vel_ned[i] * dt + 0.5 * self.acc_ned[i] * dt * dt;
            t.vel_ned[i] += self.acc_ned[i] * dt;
        }
        t
    }

    pub fn is_finite(&self) -> bool {
        self.pos_ned
            .iter()
            .chain(&self.vel_ned)
            .chain(&self.acc_ned)
            .all(|v| v.is_finite())
    }
}

/// Speed and acceleration limits of the airframe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub max_speed_mps: f64,
    pub max_accel_mps2: f64,
}

/// The point mass and its controller.
#[derive(Debug, Clone)]
pub struct PointMass {
    pub pos_ned: [f64; 3],
    pub vel_ned: [f64; 3],
    /// The acceleration of the last step (for the attitude report).
    pub acc_ned: [f64; 3],
    limits: Limits,
}

/// Position error to velocity (1/s) and velocity error to acceleration (1/s): critically damped
/// enough that a path flown with exact feed-forward is tracked to the centimetre, and a step
/// (a hold after a stop) settles without a large overshoot.
const KP: f64 = 1.5;
const KV: f64 = 5.0;

impl PointMass {
    pub fn new(pos_ned: [f64; 3], limits: Limits) -> Self {
        Self {
            pos_ned,
            vel_ned: [0.0; 3],
            acc_ned: [0.0; 3],
            limits,
        }
    }

    pub fn limits(&self) -> Limits {
        self.limits
    }

    pub fn speed(&self) -> f64 {
        norm(self.vel_ned)
    }

    /// Where the vehicle comes to rest braking at full deceleration from now: the hold point of
    /// a mode change, so a hold does not fly back to where the switch happened.
    pub fn stopping_point(&self) -> [f64; 3] {
        let a = self.limits.max_accel_mps2.max(1e-6);
        let s = self.speed();
        let mut p = self.pos_ned;
        for (pi, vi) in p.iter_mut().zip(self.vel_ned) {
            *pi += vi * s / (2.0 * a);
        }
        p
    }

    /// One step of `dt` seconds towards `target`; `None` leaves the mass where it is, at rest
    /// (disarmed).
    pub fn step(&mut self, target: Option<&Target>, dt: f64) {
        let Some(t) = target.filter(|t| t.is_finite()) else {
            self.vel_ned = [0.0; 3];
            self.acc_ned = [0.0; 3];
            return;
        };
        let err = sub(t.pos_ned, self.pos_ned);
        // Far from the target, close in no faster than braking at half the acceleration limit
        // allows, so a long step ends without overshoot; near it (metres) this is just KP.
        let fb = clamp_norm(
            scale(err, KP),
            (self.limits.max_accel_mps2 * norm(err)).sqrt(),
        );
        let v_cmd = clamp_norm(add(t.vel_ned, fb), self.limits.max_speed_mps);
        let a = clamp_norm(
            add(t.acc_ned, scale(sub(v_cmd, self.vel_ned), KV)),
            self.limits.max_accel_mps2,
        );
        // Semi-implicit Euler, the position moved by the mean of old and new velocity (exact
        // for a constant acceleration).
        let v_old = self.vel_ned;
        let v = clamp_norm(add(v_old, scale(a, dt)), self.limits.max_speed_mps);
        self.pos_ned = add(self.pos_ned, scale(add(v_old, v), 0.5 * dt));
        self.acc_ned = scale(sub(v, v_old), 1.0 / dt.max(1e-9));
        self.vel_ned = v;
        // The ground: the mass cannot sink below the local origin's altitude.
        if self.pos_ned[2] > 0.0 {
            self.pos_ned[2] = 0.0;
            self.vel_ned[2] = self.vel_ned[2].min(0.0);
        }
    }
}

pub fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn scale(a: [f64; 3], k: f64) -> [f64; 3] {
    [a[0] * k, a[1] * k, a[2] * k]
}

fn clamp_norm(v: [f64; 3], max: f64) -> [f64; 3] {
    let n = norm(v);
    if n > max && n > 0.0 {
        scale(v, max / n)
    } else {
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: Limits = Limits {
        max_speed_mps: 8.0,
        max_accel_mps2: 6.0,
    };

    /// A feasible path: a quintic rest-to-rest move of 30 m north, 10 m east and 5 m up in
    /// 10 s (peak speed about 5.9 m/s, peak acceleration about 3.6 m/s^2).
    fn path(t: f64) -> Target {
        let d = [30.0, 10.0, -5.0];
        let tf = 10.0;
        let s = (t / tf).clamp(0.0, 1.0);
        let (p, v, a) = (
            10.0 * s.powi(3) - 15.0 * s.powi(4) + 6.0 * s.powi(5),
            (30.0 * s.powi(2) - 60.0 * s.powi(3) + 30.0 * s.powi(4)) / tf,
            (60.0 * s - 180.0 * s.powi(2) + 120.0 * s.powi(3)) / (tf * tf),
        );
        Target {
            pos_ned: [d[0] * p, d[1] * p, -5.0 + d[2] * p],
            vel_ned: [d[0] * v, d[1] * v, d[2] * v],
            acc_ned: [d[0] * a, d[1] * a, d[2] * a],
        }
    }

    fn error(m: &PointMass, t: &Target) -> f64 {
        norm([
            m.pos_ned[0] - t.pos_ned[0],
            m.pos_ned[1] - t.pos_ned[1],
            m.pos_ned[2] - t.pos_ned[2],
        ])
    }

    #[test]
    fn tracks_a_feasible_path_to_centimetres_at_20_hz_setpoints() {
        let dt = 0.01;
        let mut m = PointMass::new([0.0, 0.0, -5.0], LIMITS);
        let mut worst: f64 = 0.0;
        let mut held = path(0.0);
        let mut held_at = 0.0;
        for k in 0..1200 {
            let t = k as f64 * dt;
            // Setpoints at 20 Hz, propagated in between as the simulator does.
            if k % 5 == 0 {
                held = path(t);
                held_at = t;
            }
            m.step(Some(&held.propagated(t - held_at)), dt);
            worst = worst.max(error(&m, &path(t + dt)));
        }
        assert!(worst < 0.03, "worst tracking error {worst} m");
        assert!(error(&m, &path(12.0)) < 0.01);
    }

    #[test]
    fn respects_speed_and_acceleration_limits_on_a_far_step() {
        let dt = 0.01;
        let mut m = PointMass::new([0.0; 3], LIMITS);
        m.pos_ned[2] = -10.0;
        let goal = Target::hold([100.0, 0.0, -10.0]);
        let mut top: f64 = 0.0;
        let mut furthest: f64 = 0.0;
        for _ in 0..2000 {
            let v0 = m.vel_ned;
            m.step(Some(&goal), dt);
            top = top.max(m.speed());
            let dv = norm([
                m.vel_ned[0] - v0[0],
                m.vel_ned[1] - v0[1],
                m.vel_ned[2] - v0[2],
            ]);
            assert!(dv <= LIMITS.max_accel_mps2 * dt + 1e-9, "dv {dv}");
            assert!(m.speed() <= LIMITS.max_speed_mps + 1e-9);
            furthest = furthest.max(m.pos_ned[0]);
        }
        assert!(furthest < 100.1, "overshot to {furthest}");
        assert!(top > 7.9, "reached {top} m/s");
        assert!(error(&m, &goal) < 0.05, "ended {:?}", m.pos_ned);
    }

    #[test]
    fn stopping_point_is_where_a_hold_comes_to_rest_without_flying_back() {
        let dt = 0.01;
        let mut m = PointMass::new([0.0, 0.0, -10.0], LIMITS);
        m.vel_ned = [6.0, 0.0, 0.0];
        let stop = m.stopping_point();
        assert!((stop[0] - 3.0).abs() < 1e-9, "{stop:?}");
        let hold = Target::hold(stop);
        let mut furthest: f64 = 0.0;
        for _ in 0..1000 {
            m.step(Some(&hold), dt);
            furthest = furthest.max(m.pos_ned[0]);
        }
        assert!(error(&m, &hold) < 0.01);
        assert!(furthest < stop[0] + 0.5, "overshot to {furthest}");
    }

    #[test]
    fn non_finite_or_absent_target_leaves_the_mass_at_rest() {
        let mut m = PointMass::new([1.0, 2.0, -3.0], LIMITS);
        m.vel_ned = [1.0, 0.0, 0.0];
        let mut bad = Target::hold([f64::NAN, 0.0, 0.0]);
        m.step(Some(&bad), 0.01);
        assert_eq!(m.pos_ned, [1.0, 2.0, -3.0]);
        assert_eq!(m.vel_ned, [0.0; 3]);
        bad.pos_ned[0] = 0.0;
        bad.acc_ned[1] = f64::INFINITY;
        m.step(Some(&bad), 0.01);
        m.step(None, 0.01);
        assert_eq!(m.pos_ned, [1.0, 2.0, -3.0]);
    }

    #[test]
    fn the_ground_stops_a_descent() {
        let mut m = PointMass::new([0.0, 0.0, -0.5], LIMITS);
        for _ in 0..500 {
            m.step(Some(&Target::hold([0.0, 0.0, 5.0])), 0.01);
        }
        assert_eq!(m.pos_ned[2], 0.0);
        assert!(m.vel_ned[2] <= 0.0);
    }
}
