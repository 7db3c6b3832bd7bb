//! A Python process that sends a malformed plan (python/examples/bad_plans.py: a NaN waypoint,
//! another contract version, more waypoints announced than sent) answering the mission's first
//! plan request: the executor refuses it naming the field, and the mission goes on to the same
//! map as `sim` on the same seed.

mod common;
mod python_common;

use common::{npy, run_quick, scratch, worst_difference};

#[test]
fn the_executor_refuses_malformed_python_plans_by_field() {
    let dir = scratch("pybadplans", "all");
    let reference = dir.join("sim");
    let o = run_quick("sim", &[], &reference);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let cases = [
        ("nan", "payload[3] = NaN: not finite".to_string()),
        (
            "version",
            format!(
                "contract version {}, this process speaks {}",
                terrain_msgs::CONTRACT_VERSION - 1,
                terrain_msgs::CONTRACT_VERSION
            ),
        ),
        ("too-many", "header says waypoints = 1000".to_string()),
    ];
    for (kind, needle) in cases {
        let out = dir.join(kind);
        let flown =
            python_common::fly_with_peer("python/examples/bad_plans.py", &["--kind", kind], &out);
        assert!(
            flown
                .peer_out
                .contains(&format!("restarted after the {kind} plan")),
            "{kind}: {}{}",
            flown.peer_out,
            flown.peer_err
        );
        let refusal = flown
            .log
            .lines()
            .find(|l| l.contains("executor") && l.contains(&needle));
        assert!(
            refusal.is_some(),
            "{kind}: no executor refusal naming {needle:?}:\n{}",
            flown.log
        );
        for f in ["map_mean.npy", "map_cov.npy"] {
            let worst = worst_difference(&npy(&out.join(f)), &npy(&reference.join(f)));
            assert!(worst <= 1e-9, "{kind}: {f} differs from sim's by {worst}");
        }
    }
}
