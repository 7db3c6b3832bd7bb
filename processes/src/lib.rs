//! The pipeline's OS processes, each on the `terrain-node` skeleton: a clap CLI (`--help` lists
//! its services) flattening `CommonArgs`, a struct holding the process's ports and state, and
//! its handlers (`terrain_node::Process`) run by `terrain_node::run`. `launcher` starts and
//! supervises them all; `durable` is what they keep on disk to survive a crash; `convert` moves
//! between the contract's plain data and the mapping library's types.

pub mod convert;
pub mod durable;
pub mod executor;
pub mod fusion;
pub mod ingest;
pub mod launcher;
pub mod planner;
pub mod probe;
pub mod recorder;
pub mod stress;

use std::ffi::OsString;
use std::process::ExitCode;
use terrain_mission::PlannerChoice;
use terrain_msgs::Role;

/// `--planner`'s parser, for the planner (which plans with it) and the recorder (which names it).
pub fn parse_planner(s: &str) -> Result<PlannerChoice, String> {
    s.parse()
}

/// Runs the built-in process of a role (`terrain-ipp process ROLE ARGS...`); None for a role
/// that is not a built-in process.
pub fn main_for(role: Role, args: impl IntoIterator<Item = OsString>) -> Option<ExitCode> {
    Some(match role {
        Role::Ingest => ingest::main_from(args),
        Role::Fusion => fusion::main_from(args),
        Role::Planner => planner::main_from(args),
        Role::Executor => executor::main_from(args),
        Role::Recorder => recorder::main_from(args),
        Role::Probe => probe::main_from(args),
        Role::Launcher | Role::Stress => return None,
    })
}

/// `terrain-ipp process ROLE ARGS...`: the process's exit code (2 for a usage error).
pub fn run_process(args: &[OsString]) -> i32 {
    const USAGE: &str =
        "usage: terrain-ipp process <ingest|fusion|planner|executor|recorder|probe> [ARGS]...";
    let Some(name) = args.first().and_then(|r| r.to_str()) else {
        eprintln!("{USAGE}");
        return 2;
    };
    let argv =
        std::iter::once(OsString::from(format!("terrain-{name}"))).chain(args[1..].iter().cloned());
    let code = match name.parse::<Role>().ok().and_then(|r| main_for(r, argv)) {
        Some(code) => code,
        None => {
            eprintln!(
                "error: unknown process `{name}`; expected one of ingest, fusion, planner, executor, recorder, probe"
            );
            return 2;
        }
    };
    // ExitCode has no accessor; the processes use 0, 1, 130 and EXIT_STORAGE.
    if code == ExitCode::SUCCESS {
        0
    } else if code == ExitCode::from(130) {
        130
    } else if code == ExitCode::from(terrain_node::EXIT_STORAGE) {
        i32::from(terrain_node::EXIT_STORAGE)
    } else {
        1
    }
}
