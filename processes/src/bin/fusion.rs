//! The fusion process; `--help` lists its services and flags.
fn main() -> std::process::ExitCode {
    terrain_processes::fusion::main_from(std::env::args_os())
}
