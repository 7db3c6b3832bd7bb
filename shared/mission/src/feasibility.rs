//! Can the vehicle fly a plan as planned? Its speed and acceleration against the vehicle's
//! limits, and its path against the flight bounds (the geofence). A plan that is too fast is
//! flown slower by [`Feasibility::time_scale`] (`Trajectory::time_scaled`); one that leaves the
//! bounds is not flown.

use crate::settings::flight_bounds;
use terrain_config::Config;
use terrain_planning::objective::Bounds;
use terrain_planning::trajectory::Trajectory;

/// Tolerance of the bounds check (m): a path that touches a bound at a waypoint may step a
/// rounding error past it.
pub const BOUNDS_TOLERANCE_M: f64 = 1e-6;

/// Relative margin added to a slow-down, so the slowed plan is within the limits despite
/// rounding and sampling.
pub const SCALE_MARGIN: f64 = 1e-6;

/// Most samples one check takes; a longer plan is sampled more coarsely (the segment ends are
/// always sampled).
const MAX_SAMPLES: f64 = 1e6;

/// What the vehicle can fly.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    pub max_speed_mps: f64,
    pub max_accel_mps2: f64,
    /// The flight bounds: x, y, altitude min and max.
    pub bounds: Bounds,
    /// Sampling interval of the check (s).
    pub dt_s: f64,
}

impl Limits {
    /// `planning.max_speed_mps`, `planning.max_accel_mps2`, the `[flight]` bounds and
    /// `planning.bounds_check_dt_s`.
    pub fn from_config(config: &Config) -> Self {
        Self {
            max_speed_mps: config.planning.max_speed_mps,
            max_accel_mps2: config.planning.max_accel_mps2,
            bounds: flight_bounds(config),
            dt_s: config.planning.bounds_check_dt_s,
        }
    }
}

/// The verdict on one plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Feasibility {
    /// The smallest factor (>= 1, with [`SCALE_MARGIN`]) by which the plan's segment times
    /// must be multiplied for its speed and acceleration to be within the limits; exactly 1
    /// when they already are. Speed scales with 1 / factor, acceleration with 1 / factor^2.
    /// Infinite when a limit is not positive.
    pub time_scale: f64,
    /// The first sample outside the bounds: the plan's time and the point; `None` if it stays
    /// inside (time scaling does not change the path, so this holds for the slowed plan too).
    pub leaves_bounds: Option<(f64, [f64; 3])>,
    /// The plan's largest speed (m/s) and acceleration (m/s^2), as planned.
    pub max_speed_mps: f64,
    pub max_accel_mps2: f64,
}

impl Feasibility {
    /// The plan may be flown (possibly slowed down).
    pub fn flyable(&self) -> bool {
        self.leaves_bounds.is_none() && self.time_scale.is_finite()
    }
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// The sample times: every `dt` from 0, every segment end, and the end, ascending.
fn sample_times(t: &Trajectory, dt: f64) -> Vec<f64> {
    let duration = t.duration();
    let dt = if dt.is_finite() && dt > 0.0 {
        dt.max(duration / MAX_SAMPLES)
    } else {
        duration.max(f64::MIN_POSITIVE)
    };
    let steps = (duration / dt).floor() as usize;
    let mut times: Vec<f64> = (0..=steps).map(|k| k as f64 * dt).collect();
    let mut end = 0.0;
    for d in t.segment_durations() {
        end += d;
        times.push(end.min(duration));
    }
    times.push(duration);
    times.sort_by(f64::total_cmp);
    times.dedup();
    times
}

/// The largest of `f` over the samples, each local maximum refined between its neighbours
/// (golden section), so a peak between two samples is not underestimated.
fn peak(times: &[f64], f: impl Fn(f64) -> f64) -> f64 {
    let values: Vec<f64> = times.iter().map(|&t| f(t)).collect();
    let mut best = values.iter().copied().fold(0.0, f64::max);
    for i in 0..values.len() {
        let left = i.checked_sub(1).map_or(f64::NEG_INFINITY, |j| values[j]);
        let right = values.get(i + 1).copied().unwrap_or(f64::NEG_INFINITY);
        let plateau = values[i] == left && values[i] == right;
        if values[i] < left || values[i] < right || plateau {
            continue;
        }
        let lo = times[i.saturating_sub(1)];
        let hi = times[(i + 1).min(times.len() - 1)];
        best = best.max(golden_max(&f, lo, hi));
    }
    best
}

/// The maximum of `f` on `[lo, hi]`, assuming one peak there.
fn golden_max(f: &impl Fn(f64) -> f64, mut lo: f64, mut hi: f64) -> f64 {
    const R: f64 = 0.618_033_988_749_894_9;
    let mut a = hi - R * (hi - lo);
    let mut b = lo + R * (hi - lo);
    let (mut fa, mut fb) = (f(a), f(b));
    for _ in 0..60 {
        if fa < fb {
            lo = a;
            a = b;
            fa = fb;
            b = lo + R * (hi - lo);
            fb = f(b);
        } else {
            hi = b;
            b = a;
            fb = fa;
            a = hi - R * (hi - lo);
            fa = f(a);
        }
    }
    fa.max(fb)
}

/// Checks a plan against the vehicle's limits and the flight bounds.
pub fn check(t: &Trajectory, l: &Limits) -> Feasibility {
    let times = sample_times(t, l.dt_s);
    let max_speed = peak(&times, |s| norm(t.velocity(s)));
    let max_accel = peak(&times, |s| norm(t.acceleration(s)));
    let needed = (max_speed / l.max_speed_mps)
        .max((max_accel / l.max_accel_mps2).sqrt())
        .max(1.0);
    // `f64::max` drops a NaN (0 / 0: a plan at rest against a zero limit needs no slowing).
    let time_scale = if needed > 1.0 {
        needed * (1.0 + SCALE_MARGIN)
    } else {
        1.0
    };
    let b = &l.bounds;
    let tol = BOUNDS_TOLERANCE_M;
    let leaves_bounds = times.iter().find_map(|&s| {
        let p = t.position(s);
        let inside = (0..3).all(|k| p[k] >= b.min[k] - tol && p[k] <= b.max[k] + tol);
        (!inside).then_some((s, p))
    });
    Feasibility {
        time_scale,
        leaves_bounds,
        max_speed_mps: max_speed,
        max_accel_mps2: max_accel,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use terrain_planning::trajectory::TrajectoryOptions;

    const PATH: [[f64; 3]; 4] = [
        [0.0, 0.0, 5.0],
        [6.0, 2.0, 6.0],
        [3.0, 8.0, 7.0],
        [-4.0, 5.0, 6.0],
    ];

    fn plan(times: &[f64]) -> Trajectory {
        Trajectory::with_times(&PATH, times, &TrajectoryOptions::PAPER).unwrap()
    }

    /// Maxima by brute force, independent of the check's sampling.
    fn dense_max(t: &Trajectory) -> (f64, f64) {
        let n = 200_000;
        (0..=n).fold((0.0, 0.0), |(v, a), i| {
            let s = t.duration() * i as f64 / n as f64;
            (v.max(norm(t.velocity(s))), a.max(norm(t.acceleration(s))))
        })
    }

    fn limits(max_speed_mps: f64, max_accel_mps2: f64) -> Limits {
        Limits {
            max_speed_mps,
            max_accel_mps2,
            bounds: Bounds {
                min: [-10.0, -10.0, 1.0],
                max: [10.0, 10.0, 12.0],
            },
            dt_s: 0.1,
        }
    }

    #[test]
    fn maxima_match_a_dense_search() {
        let t = plan(&[2.0, 3.0, 2.5]);
        let (v, a) = dense_max(&t);
        let f = check(&t, &limits(100.0, 100.0));
        assert!(
            (f.max_speed_mps - v).abs() < 1e-6 * v,
            "{} vs {v}",
            f.max_speed_mps
        );
        assert!(
            (f.max_accel_mps2 - a).abs() < 1e-6 * a,
            "{} vs {a}",
            f.max_accel_mps2
        );
    }

    #[test]
    fn a_plan_within_the_limits_is_flown_as_planned() {
        let t = plan(&[4.0, 5.0, 4.0]);
        let (v, a) = dense_max(&t);
        let f = check(&t, &limits(v * 1.01, a * 1.01));
        assert_eq!(f.time_scale, 1.0);
        assert_eq!(f.leaves_bounds, None);
        assert!(f.flyable());
    }

    /// Limits at `speed` and `accel` times the plan's maxima: the check must slow it by
    /// `expected`, after which the slowed plan is within both limits.
    fn assert_slowed_by(speed: f64, accel: f64, expected: f64) {
        let t = plan(&[2.0, 3.0, 2.5]);
        let (v, a) = dense_max(&t);
        let l = limits(v * speed, a * accel);
        let f = check(&t, &l);
        assert!((f.time_scale - expected).abs() < 1e-4, "{}", f.time_scale);
        assert!(f.time_scale > expected);
        let slowed = t.time_scaled(f.time_scale);
        assert_eq!(check(&slowed, &l).time_scale, 1.0);
        let (v2, a2) = dense_max(&slowed);
        assert!(v2 <= l.max_speed_mps, "{v2} > {}", l.max_speed_mps);
        assert!(a2 <= l.max_accel_mps2, "{a2} > {}", l.max_accel_mps2);
    }

    #[test]
    fn a_plan_twice_too_fast_is_slowed_by_two_and_then_feasible() {
        // Speed-limited: acceleration would allow a factor of 1.
        assert_slowed_by(0.5, 10.0, 2.0);
    }

    #[test]
    fn an_acceleration_limit_slows_by_the_square_root() {
        assert_slowed_by(10.0, 1.0 / 3.0, 3f64.sqrt());
    }

    #[test]
    fn a_plan_leaving_the_bounds_is_found_at_the_first_sample_outside() {
        let t = plan(&[4.0, 5.0, 4.0]);
        let mut l = limits(100.0, 100.0);
        // The path reaches x = 6 at the first waypoint; the fence is at x = 5.
        l.bounds.max[0] = 5.0;
        let f = check(&t, &l);
        let (at, p) = f.leaves_bounds.expect("leaves the bounds");
        assert!(!f.flyable());
        assert!(
            p[0] > 5.0 + BOUNDS_TOLERANCE_M && at < 4.0 + 1e-9,
            "{at} {p:?}"
        );
        assert_eq!(p, t.position(at));
        // The first crossing, by bisection; the check reports the first 0.1 s sample after it.
        let (mut lo, mut hi) = (0.0, 4.0);
        for _ in 0..100 {
            let mid = 0.5 * (lo + hi);
            if t.position(mid)[0] > 5.0 + BOUNDS_TOLERANCE_M {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        let expected = (hi / 0.1).ceil() * 0.1;
        assert!((at - expected).abs() < 1e-9, "{at} vs {expected}");
        // Inside the bounds the same plan passes.
        assert_eq!(check(&t, &limits(100.0, 100.0)).leaves_bounds, None);
    }

    #[test]
    fn the_config_gives_the_limits() {
        let c = Config::paper_sim();
        let l = Limits::from_config(&c);
        assert_eq!(l.max_speed_mps, c.planning.max_speed_mps);
        assert_eq!(l.max_accel_mps2, c.planning.max_accel_mps2);
        assert_eq!(l.dt_s, c.planning.bounds_check_dt_s);
        assert_eq!(l.bounds.max[2], c.flight.altitude_max_m);
        assert_eq!(l.bounds.min[0], c.flight.x_min_m);
    }

    #[test]
    fn a_zero_limit_cannot_be_met() {
        let t = plan(&[2.0, 3.0, 2.5]);
        assert_eq!(check(&t, &limits(0.0, 1.0)).time_scale, f64::INFINITY);
        assert!(!check(&t, &limits(1.0, 0.0)).flyable());
    }
}
