//! An example of a swapped-in process: a planner written against the contract (`terrain-msgs`)
//! and the process skeleton (`terrain-node`) alone, that ignores the map and answers every plan
//! request with the lawnmower pattern (marked as the mission's last plan). Use it with
//! `[pipeline.commands] planner = ["target/release/terrain-coverage-planner"]` (built by
//! `cargo build --release -p terrain-coverage-planner`, or `--workspace`).
//!
//! It takes the standard process arguments (the launcher appends them) and ignores the ones it
//! does not need.

use clap::Parser;
use std::process::ExitCode;
use terrain_config::Config;
use terrain_msgs::{
    CONTRACT_VERSION, PlanHeader, PlanParts, PlanRequest, Role, Service, encode_plan,
};
use terrain_node::bus::{Pub, SnapshotSub, Sub, slice_publisher, subscriber};
use terrain_node::{CommonArgs, Flow, Node, Outcome, Process};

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

terrain_node::process_args!(Args);

struct Coverage<'a> {
    config: &'a Config,
    requests: Sub<PlanRequest>,
    plans: Pub<[f64], PlanHeader>,
    /// Values the plan publisher has room for.
    max_values: usize,
    // Subscribed so the executor counts a planner on the snapshot service; never read.
    _snapshots: SnapshotSub,
}

impl Process for Coverage<'_> {
    // Under the launcher (`--state-dir`), stay until the recorder has the plan (FINISHED): a
    // publisher that leaves takes its unread samples along.
    fn own_part_done(&self, node: &Node) -> bool {
        node.done().is_some()
    }

    fn step(&mut self, _node: &mut Node) -> anyhow::Result<Flow> {
        while let Some(r) = self.requests.receive()? {
            let r = *r.payload();
            // The coverage trajectory the config asks for (moving to terrain-mission).
            let traj = terrain_mission::coverage_plan(self.config)?;
            let parts = PlanParts {
                waypoints: vec![traj.position(0.0), traj.position(traj.duration())],
                lattice_waypoints: Vec::new(),
                durations_s: traj.segment_durations().to_vec(),
                coefficients: traj.coefficients().to_vec(),
            };
            let payload = encode_plan(&parts);
            if payload.len() > self.max_values {
                anyhow::bail!(
                    "plan {}: {} values do not fit the plan service's {}",
                    r.plan,
                    payload.len(),
                    self.max_values
                );
            }
            let mut sample = self.plans.loan_slice_uninit(payload.len())?;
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
            terrain_node::wake_peers();
            tracing::info!(
                "coverage-planner: plan {} sent ({:.1} s)",
                r.plan,
                traj.duration()
            );
        }
        Ok(Flow::Wait)
    }
}

fn run(args: &Args, config: &Config) -> anyhow::Result<Outcome> {
    let mut node = Node::open(Role::Planner, &args.common, config)?;
    let bus = &node.bus;
    // The bus sizes the plan service for the longest plan of the config, coverage included.
    let max_values = bus.sizing.max_len(Service::Plan);
    let mut planner = Coverage {
        config,
        max_values,
        requests: subscriber(&bus.plan_requests()?, "plan_request")?,
        _snapshots: subscriber(&bus.snapshots()?, "snapshot")?,
        plans: slice_publisher(&bus.plans()?, "plan", max_values, true)?,
    };
    terrain_node::run(&mut node, &mut planner)
}

fn main() -> ExitCode {
    terrain_node::main("coverage-planner", std::env::args_os(), run)
}
