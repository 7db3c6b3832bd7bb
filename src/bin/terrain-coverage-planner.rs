//! An example of a swapped-in process: a planner written against the contract crate alone that
//! ignores the map and answers the first plan request with the lawnmower pattern (marked as the
//! mission's last plan). Use it with
//! `[pipeline.commands] planner = ["target/release/terrain-coverage-planner"]` (built with the
//! front door: `cargo build --release`).
//!
//! It takes the standard process arguments (the launcher appends them) and ignores the ones it
//! does not need.

use clap::Parser;
use std::process::ExitCode;
use terrain_msgs::bus::{Bus, MAX_PLAN_VALUES, slice_publisher, subscriber};
use terrain_msgs::{CONTRACT_VERSION, PlanHeader, PlanParts, encode_plan, status};
use terrain_processes::common::{CommonArgs, Ending, Outcome, exit_code, init_tracing};

#[derive(Debug, Parser)]
#[command(
    name = "terrain-coverage-planner",
    about = "Example replacement planner: always the lawnmower pattern (subscribes plan_request, \
             snapshot, status; publishes plan)"
)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    /// Accepted for compatibility with the launcher; this planner always flies coverage.
    #[arg(long)]
    planner: Option<String>,
}

fn run(args: &Args) -> anyhow::Result<Outcome> {
    let config = args.common.load_config()?;
    let bus = Bus::new(&args.common.domain, "coverage-planner")?;
    let poll = args.common.poll(&config);
    let requests = subscriber(&bus.plan_requests()?, "plan_request")?;
    let status_sub = subscriber(&bus.status()?, "status")?;
    // Subscribed so the executor counts a planner on the snapshot service; never read.
    let _snapshots = subscriber(&bus.snapshots()?, "snapshot")?;
    let plans = slice_publisher(&bus.plans()?, "plan", MAX_PLAN_VALUES, true)?;
    // Under the launcher (`--state-dir`), stay until the recorder has the plan (FINISHED): a
    // publisher that leaves takes its unread samples along.
    let mut ending = Ending::new(args.common.state_dir.is_some(), &config);
    let mut done = false;
    loop {
        while let Some(s) = status_sub.receive()? {
            ending.observe(s.payload().kind);
            done |= s.payload().kind == status::DONE;
        }
        if ending.may_exit(done) {
            return Ok(Outcome::Done);
        }
        while let Some(r) = requests.receive()? {
            let r = *r.payload();
            let traj = terrain_mission::coverage_plan(&config)?;
            let parts = PlanParts {
                waypoints: vec![traj.position(0.0), traj.position(traj.duration())],
                lattice_waypoints: Vec::new(),
                durations_s: traj.segment_durations().to_vec(),
                coefficients: traj.coefficients().to_vec(),
            };
            let payload = encode_plan(&parts);
            let mut sample = plans.loan_slice_uninit(payload.len())?;
            *sample.user_header_mut() = PlanHeader {
                contract: CONTRACT_VERSION,
                last: 1,
                plan: r.plan,
                waypoints: parts.waypoints.len() as u64,
                segments: traj.segment_count() as u64,
                coeffs: traj.coeffs_per_axis() as u64,
                derivative: traj.cost_derivative() as u64,
                ..PlanHeader::default()
            };
            sample.write_from_slice(&payload).send()?;
            tracing::info!(
                "coverage-planner: plan {} sent ({:.1} s)",
                r.plan,
                traj.duration()
            );
        }
        if !bus.wait(poll) {
            return Ok(Outcome::Interrupted);
        }
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    init_tracing("coverage-planner", &args.common.log_level);
    exit_code("coverage-planner", run(&args))
}
