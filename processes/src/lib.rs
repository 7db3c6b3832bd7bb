//! The pipeline's OS processes. Each module is one process with the same shape: a clap CLI
//! (`--help` lists its services), the shared config, tracing to stderr, and a `run()` that
//! blocks in `node.wait` so SIGINT/SIGTERM end it cleanly. `launcher` starts them all.

pub mod common;
pub mod durable;
pub mod executor;
pub mod fusion;
pub mod ingest;
pub mod launcher;
pub mod planner;
pub mod probe;
pub mod recorder;
pub mod stress;
