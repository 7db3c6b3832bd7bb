//! `terrain-ipp`: the front door. Each subcommand is a small wrapper over the shared libraries.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use std::path::{Path, PathBuf};
use terrain_config::footprint::{Footprint, Workload};
use terrain_config::{Config, KernelKind, NoiseModel};

#[derive(Parser, Debug)]
#[command(
    name = "terrain-ipp",
    version,
    about = "Multiresolution mapping and informative path planning for UAV terrain monitoring",
    long_about = "Multiresolution mapping and informative path planning for UAV terrain monitoring \
                  (Popovic et al., IROS 2017).\n\nWithout --config every command uses the built-in \
                  defaults: the paper's simulation set-up (configs/paper-sim.toml)."
)]
struct Cli {
    /// Log filter (error, warn, info, debug, trace, or a tracing directive).
    #[arg(long, global = true, default_value = "info")]
    log_level: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Debug, Clone)]
struct ConfigArg {
    /// Config file (TOML). Default: the built-in paper-sim preset.
    #[arg(long, short)]
    config: Option<PathBuf>,
}

impl ConfigArg {
    fn load(&self) -> Result<Config> {
        match &self.config {
            Some(p) => Ok(Config::load(p)?),
            None => Ok(Config::paper_sim()),
        }
    }
}

/// What `sim` and `mission` both take: the config, the planner, the seed and the budget.
#[derive(Args, Debug, Clone)]
struct FlightArgs {
    #[command(flatten)]
    config: ConfigArg,
    /// Planner: cmaes (lattice search refined by CMA-ES, the paper's method), lattice (search
    /// only), ip (lattice refined by interior point), bo (lattice refined by Bayesian
    /// optimisation), rig-tree (receding-horizon RIG-tree) or coverage (the lawnmower).
    #[arg(long, default_value = "cmaes")]
    planner: String,
    /// Seed of the ground truth, the camera noise and the planner.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Override the flight-time budget (seconds).
    #[arg(long, allow_negative_numbers = true)]
    budget_s: Option<f64>,
}

impl FlightArgs {
    /// The planner and the config with the budget override applied (not yet validated).
    fn resolve(&self) -> Result<(terrain_mission::PlannerChoice, Config)> {
        let planner: terrain_mission::PlannerChoice = self
            .planner
            .parse()
            .map_err(|e: String| anyhow::anyhow!("--planner: {e}"))?;
        let mut cfg = self.config.load()?;
        if let Some(b) = self.budget_s {
            cfg.flight.budget_s = b;
        }
        Ok((planner, cfg))
    }
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Validate a config file and print it fully resolved.
    CheckConfig {
        /// The config file.
        file: PathBuf,
    },
    /// Fuse your own flight plan (a CSV of capture poses) over a simulated field, or a folder
    /// of real images with their poses (`--images`).
    Survey {
        #[command(flatten)]
        config: ConfigArg,
        /// CSV with header `x,y,altitude` (metres, config frame) and optionally `t_s`; with
        /// `--images`, the folder's poses file (default DIR/poses.csv).
        #[arg(long, required_unless_present = "images")]
        poses: Option<PathBuf>,
        /// A folder of images (PNG, JPEG, TIFF) and a poses.csv with the columns `image, t_s,
        /// x_m, y_m, altitude_m, yaw_deg[, roll_deg, pitch_deg]`, imaged by the config's
        /// `[camera]`; fused in the file's order.
        #[arg(long, value_name = "DIR")]
        images: Option<PathBuf>,
        /// Seed of the ground truth and the camera noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Run directory to write. Default: runs/survey-<seed>.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Render the images the config's `[camera]` would take of the seed's ground truth from
    /// each pose, with a poses.csv, the calibration and the field: a folder `survey --images`
    /// reads.
    Render {
        #[command(flatten)]
        config: ConfigArg,
        /// Seed of the ground truth.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Poses CSV (`x_m, y_m, altitude_m` and optionally `image, t_s, yaw_deg, roll_deg,
        /// pitch_deg`).
        #[arg(long)]
        poses: PathBuf,
        /// Folder to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Fuse a finished run's measurements again under another config (prior, sensor model), or
    /// with `--from-images` the images of an image survey (another camera or index), into a
    /// new run directory.
    Replay {
        /// The run directory of a `sim`, `mission` or `survey`.
        run: PathBuf,
        /// The config to fuse under (default: the run's own config.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Measure the run's images afresh (a run of `survey --images`).
        #[arg(long)]
        from_images: bool,
        /// Run directory to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Fly a simulated mission in one process: replan, fly, capture, fuse until the budget is spent.
    Sim {
        #[command(flatten)]
        flight: FlightArgs,
        /// Override the start position `x,y,altitude` (metres).
        #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
        start: Option<Vec<f64>>,
        /// Worker threads of the optimiser (0: all cores); results do not depend on it.
        #[arg(long)]
        threads: Option<usize>,
        /// Run directory to write. Default: runs/sim-<planner>-<seed>.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Fly a simulated mission through the multi-process pipeline: ingest, fusion, planner,
    /// executor and recorder as separate OS processes over iceoryx2 shared memory.
    Mission {
        #[command(flatten)]
        flight: FlightArgs,
        /// lockstep: deterministic, the same results as `sim`; realtime: wall clock times
        /// --speed, planning time charged to the budget. Default: lockstep, realtime for the
        /// MAVLink executor.
        #[arg(long, value_enum)]
        clock: Option<terrain_node::Clock>,
        /// What flies the plans: the simulated vehicle or an autopilot over MAVLink (default:
        /// the config's `[executor] kind`).
        #[arg(long, value_enum)]
        executor: Option<terrain_config::ExecutorKind>,
        /// The autopilot's MAVLink URL (`udpin:0.0.0.0:14540`, `udpout:HOST:PORT`,
        /// `tcpout:HOST:PORT`, `serial:/dev/ttyACM0:921600`); implies `--executor mavlink`.
        #[arg(long, value_name = "URL")]
        mavlink: Option<String>,
        /// Let the MAVLink executor arm the vehicle and switch it to OFFBOARD / GUIDED itself
        /// (`mavlink.take_control`); by default the pilot does.
        #[arg(long)]
        take_control: bool,
        /// Realtime speed factor (mission seconds per wall second).
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// Show the mission in the Rerun viewer and record it (`recording.rrd` in the run
        /// directory): runs python/viewer.py with the project's .venv (docs/IMAGERY.md,
        /// "Seeing it"). `pipeline.viewer` names another viewer command.
        #[arg(long)]
        viewer: bool,
        /// Fly nothing: play a folder of recorded images (a poses.csv and its images, as
        /// `survey --images` reads) at their timestamps through the pipeline, measured by the
        /// config's `[camera]` (executor kind `images`, camera source `images`).
        #[arg(long, value_name = "DIR")]
        images: Option<PathBuf>,
        /// Run directory to write. Default: runs/mission-<planner>-<seed>.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Remove what dead launchers left behind (state folders, iceoryx2 files in shared memory);
    /// a running mission's are never touched. `mission` does the same when it starts.
    Clean {
        /// The config whose `pipeline.state_root` holds the state folders (default: the built-in
        /// defaults' root).
        #[command(flatten)]
        config: ConfigArg,
        /// Print what would be removed and why, remove nothing.
        #[arg(long)]
        dry_run: bool,
    },
    /// Latency stress test: the real ingest, fusion and planner processes and K snapshot-holding
    /// probes under a synthetic camera load; per-hop latency percentiles, throughput, CPU and
    /// peak RSS per process (stress.csv, latency-*.png).
    Stress {
        #[command(flatten)]
        config: ConfigArg,
        /// Camera rate (captures per second).
        #[arg(long, default_value_t = 0.15, allow_negative_numbers = true)]
        camera_hz: f64,
        /// Cells each capture measures (the camera's footprint is sized to it; no downsampling).
        #[arg(long, default_value_t = 169)]
        batch_cells: usize,
        /// Map cells (a square grid of the config's resolution).
        #[arg(long, default_value_t = 1600)]
        map_cells: usize,
        /// Snapshot-holding probes (planners evaluating), besides the real lattice planner.
        #[arg(long, default_value_t = 2)]
        planners: usize,
        /// How long each probe holds a snapshot (ms).
        #[arg(long, default_value_t = 500.0)]
        hold_ms: f64,
        /// Probes poll for snapshots without sleeping (one busy core each): the hand-over
        /// without the wake-up of a sleeping reader.
        #[arg(long)]
        spin_probes: bool,
        /// Seconds of captures per point.
        #[arg(long, default_value_t = 20.0, allow_negative_numbers = true)]
        duration_s: f64,
        /// Spin one busy thread per core beside the pipeline.
        #[arg(long)]
        background_load: bool,
        /// Run the grid of rates (0.15 .. 50 Hz) x batch sizes (49, 225, 361) at --map-cells.
        #[arg(long)]
        sweep: bool,
        #[arg(long)]
        out: PathBuf,
    },
    /// Benchmark planners as the paper's Table I and Fig. 5: every method flies the same ground
    /// truths (trial k = seed S + k); resumable (finished runs in DIR/runs are kept).
    Bench {
        #[command(flatten)]
        config: ConfigArg,
        /// Number of trials (ground-truth seeds).
        #[arg(long)]
        trials: usize,
        /// Comma-separated methods (lattice, cmaes, ip, bo, rig-tree, coverage) or `all`.
        #[arg(long, default_value = "all")]
        methods: String,
        /// Output folder: runs/<method>-<seed>/, trials.csv, table.md, table.csv, figures.
        #[arg(long)]
        out: PathBuf,
        /// Missions flown at once (default: the number of cores); each one's CMA-ES then uses
        /// one thread. Results do not depend on it.
        #[arg(long)]
        jobs: Option<usize>,
        /// Seed of the first trial.
        #[arg(long, default_value_t = 1)]
        seed_base: u64,
        /// Camera noise: `correct` (std = sqrt(variance)) or `authors-bug` (the authors'
        /// simulator: std = variance). Default: the config's `sensor.noise_model`.
        #[arg(long, value_enum)]
        noise: Option<NoiseModel>,
    },
    /// A simulated vehicle that speaks MAVLink like a PX4 or ArduPilot autopilot: a point mass
    /// with the autopilot's mode logic, for flying `mission --executor mavlink` without a drone.
    VehicleSim {
        #[command(flatten)]
        args: terrain_vehicle_sim::VehicleSimArgs,
    },
    /// Fit GP hyperparameters to example maps by maximising the log marginal likelihood.
    TrainGp {
        /// Cell size of the maps, metres.
        #[arg(long)]
        resolution_m: f64,
        /// Covariance function.
        #[arg(long, value_enum, default_value = "matern32")]
        kernel: KernelKind,
        /// Maps as 2-D .npy arrays (all the same shape).
        #[arg(required = true)]
        maps: Vec<PathBuf>,
    },
}

fn main() {
    // `terrain-ipp process ROLE ARGS...` runs one pipeline process (how the launcher starts the
    // built-in ones, so a fresh build needs no other binary); its arguments are the process's own.
    let args: Vec<std::ffi::OsString> = std::env::args_os().collect();
    if args.get(1).is_some_and(|a| a == "process") {
        std::process::exit(terrain_processes::run_process(&args[2..]));
    }
    let cli = Cli::parse();
    init_tracing(&cli.log_level);
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// The shipped viewer of this checkout: python/viewer.py under the project's .venv (which
/// `scripts/test.sh` makes with rerun-sdk), else the system's python3.
fn default_viewer() -> Vec<String> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let venv = root.join(".venv/bin/python3");
    let python = if venv.is_file() {
        venv.display().to_string()
    } else {
        "python3".to_string()
    };
    vec![python, root.join("python/viewer.py").display().to_string()]
}

/// Runs a command that writes the run directory `out`, its log lines also going, timestamped,
/// to `out/logs/COMMAND.log` (written beside `out` while it runs, moved in once `out` is whole).
fn logged<T>(out: &Path, command: &str, body: impl FnOnce() -> Result<T>) -> Result<T> {
    let staged =
        terrain_record::rundir::hidden_sibling(out, &format!("log-{}", std::process::id()));
    if let Err(e) = terrain_node::logs::attach(&staged) {
        tracing::warn!("no log file: {}: {e}", staged.display());
    }
    let result = body();
    terrain_node::logs::detach();
    if result.is_ok() && out.join("summary.json").is_file() {
        let logs = out.join("logs");
        let moved = std::fs::create_dir_all(&logs)
            .and_then(|()| std::fs::rename(&staged, logs.join(format!("{command}.log"))));
        if let Err(e) = moved {
            tracing::warn!("cannot move the log into {}: {e}", logs.display());
        }
    }
    let _ = std::fs::remove_file(&staged);
    result
}

fn init_tracing(level: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(level))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    use tracing_subscriber::layer::SubscriberExt as _;
    use tracing_subscriber::util::SubscriberInitExt as _;
    // The terminal gets short lines; a run's log file (once attached) gets them timestamped.
    tracing_subscriber::registry()
        .with(filter)
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(std::io::stderr)
                .with_target(false)
                .without_time(),
        )
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(terrain_node::logs::FileSink)
                .with_target(false),
        )
        .init();
}

fn run(cli: Cli) -> Result<()> {
    let cli_log_level = cli.log_level.clone();
    match cli.command {
        Command::CheckConfig { file } => {
            let config = Config::load(&file)?;
            // The heaviest command: the whole pipeline, its state folder and a run directory.
            let f = fits(
                &config,
                Workload::Mission,
                Some(Path::new("runs")),
                Some(&terrain_processes::launcher::state_root_path(
                    &config.pipeline,
                )),
            )?;
            print!("{}", config.to_toml_string());
            eprintln!("{}", fit_summary(&f));
            Ok(())
        }
        Command::Survey {
            config,
            poses,
            images,
            seed,
            out,
        } => {
            let cfg = config.load()?;
            let out = out.unwrap_or_else(|| PathBuf::from(format!("runs/survey-{seed}")));
            let report = if let Some(dir) = images {
                let poses_file = poses.clone().unwrap_or_else(|| dir.join("poses.csv"));
                let frames = terrain_imaging::dataset::read_poses(&poses_file)?.len() as u64;
                fits(&cfg, Workload::Survey { frames }, Some(&out), None)?;
                logged(&out, "survey", || {
                    Ok(terrain_ipp::imagery::survey(
                        &cfg,
                        &dir,
                        poses.as_deref(),
                        seed,
                        &out,
                        &mut |l| tracing::info!("{l}"),
                    )?)
                })?
            } else {
                let poses = poses.context("--poses is required without --images")?;
                let pose_list = terrain_record::poses::read_poses(&poses)?;
                let frames = pose_list.len() as u64;
                fits(&cfg, Workload::Survey { frames }, Some(&out), None)?;
                logged(&out, "survey", || {
                    Ok(terrain_ipp::survey::run(
                        &cfg,
                        &pose_list,
                        &poses,
                        seed,
                        &out,
                        &mut |line| tracing::info!("{line}"),
                    )?)
                })?
            };
            let m = report.final_metrics;
            println!(
                "survey: {} captures, {} measurements fused; Tr(P) = {:.4}, RMSE = {:.4}, WRMSE = {:.4}, MLL = {:.4}, WMLL = {:.4}",
                report.frames, report.measurements, m.trace, m.rmse, m.wrmse, m.mll, m.wmll
            );
            println!("run directory: {}", report.out.display());
            Ok(())
        }
        Command::Replay {
            run,
            config,
            from_images,
            out,
        } => {
            let cfg = match config {
                Some(p) => Config::load(&p)?,
                None => terrain_ipp::replay::run_config(&run)?,
            };
            let frames = std::fs::read_to_string(run.join("measurements.csv"))
                .map_or(0, |t| t.lines().count() as u64);
            fits(&cfg, Workload::Survey { frames }, Some(&out), None)?;
            let report = logged(&out, "replay", || {
                Ok(terrain_ipp::replay::replay(
                    &run,
                    &cfg,
                    from_images,
                    &out,
                    &mut |l| tracing::info!("{l}"),
                )?)
            })?;
            let m = report.final_metrics;
            println!(
                "replay: {} captures, {} measurements fused; Tr(P) = {:.4}, RMSE = {:.4}",
                report.frames, report.measurements, m.trace, m.rmse
            );
            println!("run directory: {}", report.out.display());
            Ok(())
        }
        Command::Render {
            config,
            seed,
            poses,
            out,
        } => {
            let cfg = config.load()?;
            let report = terrain_ipp::imagery::render(&cfg, seed, &poses, &out)?;
            println!(
                "render: {} images of seed {seed} in {}",
                report.images,
                report.out.display()
            );
            Ok(())
        }
        Command::Sim {
            flight,
            start,
            threads,
            out,
        } => {
            let seed = flight.seed;
            let (planner, mut cfg) = flight.resolve()?;
            if let Some(s) = start {
                if s.len() != 3 {
                    anyhow::bail!(
                        "--start: expected x,y,altitude (3 numbers), got {} values",
                        s.len()
                    );
                }
                cfg.flight.start_x_m = s[0];
                cfg.flight.start_y_m = s[1];
                cfg.flight.start_altitude_m = s[2];
            }
            if let Some(t) = threads {
                cfg.cmaes.threads = t;
            }
            // Overrides go through the same validation as the file.
            cfg.validate()?;
            let out =
                out.unwrap_or_else(|| PathBuf::from(format!("runs/sim-{}-{seed}", planner.name())));
            fits(&cfg, Workload::Sim, Some(&out), None)?;
            let report = logged(&out, "sim", || {
                Ok(terrain_ipp::sim::run(
                    &cfg,
                    planner,
                    seed,
                    &out,
                    &mut |line| tracing::info!("{line}"),
                )?)
            })?;
            print_sim_report(&report);
            Ok(())
        }
        Command::Mission {
            flight,
            clock,
            executor,
            mavlink,
            take_control,
            speed,
            viewer,
            images,
            out,
        } => {
            use terrain_config::ExecutorKind;
            let seed = flight.seed;
            let (planner, mut cfg) = flight.resolve()?;
            if !(speed.is_finite() && speed > 0.0) {
                bail!("--speed = {speed}: must be finite and > 0");
            }
            if let Some(url) = mavlink {
                if executor == Some(ExecutorKind::Sim) {
                    bail!("--mavlink {url} needs --executor mavlink (got --executor sim)");
                }
                cfg.mavlink.url = url;
                cfg.executor.kind = ExecutorKind::Mavlink;
            }
            if let Some(kind) = executor {
                cfg.executor.kind = kind;
            }
            cfg.mavlink.take_control |= take_control;
            if let Some(dir) = images {
                let Some(camera) = cfg.camera.as_mut() else {
                    bail!("--images needs a [camera] section in the config (docs/IMAGERY.md)");
                };
                camera.source = terrain_config::CameraSource::Images;
                cfg.executor.kind = ExecutorKind::Images;
                cfg.executor.images_dir = Some(
                    std::path::absolute(&dir)
                        .with_context(|| format!("--images {}", dir.display()))?,
                );
            }
            if viewer && cfg.pipeline.viewer.is_empty() {
                cfg.pipeline.viewer = default_viewer();
            }
            let clock = match (cfg.executor.kind, clock) {
                (ExecutorKind::Mavlink, Some(terrain_node::Clock::Lockstep)) => {
                    bail!("--clock lockstep: the MAVLink executor flies on the wall clock")
                }
                (ExecutorKind::Mavlink, _) if speed != 1.0 => {
                    bail!("--speed = {speed}: the MAVLink executor flies at --speed 1")
                }
                (ExecutorKind::Mavlink, _) => terrain_node::Clock::Realtime,
                (ExecutorKind::Sim | ExecutorKind::Images, c) => {
                    c.unwrap_or(terrain_node::Clock::Lockstep)
                }
            };
            cfg.validate()?;
            let out = out.unwrap_or_else(|| {
                PathBuf::from(format!("runs/mission-{}-{seed}", planner.name()))
            });
            // The launcher keeps the processes' state folders under the state root.
            fits(
                &cfg,
                Workload::Mission,
                Some(&out),
                Some(&terrain_processes::launcher::state_root_path(&cfg.pipeline)),
            )?;
            let args = terrain_processes::launcher::MissionArgs {
                config: cfg,
                clock,
                speed,
                planner,
                seed,
                out,
                log_level: cli_log_level.clone(),
                self_exe: std::env::current_exe().context("locate the terrain-ipp executable")?,
            };
            let report = terrain_processes::launcher::run_mission(&args)?;
            print_mission_report(&report.out)?;
            Ok(())
        }
        Command::Clean { config, dry_run } => {
            use terrain_processes::launcher;
            // A root that does not exist holds no state folders; clean still frees shared memory.
            let root = launcher::state_root_path(&config.load()?.pipeline);
            let found = launcher::clean(&root, dry_run);
            for f in &found {
                println!("{}", f.describe(dry_run));
            }
            let dead = found.iter().filter(|f| f.removed()).count();
            let failed = found.iter().map(|f| f.failed.len()).sum::<usize>();
            println!(
                "{dead} dead launcher(s) {} (state root {})",
                if dry_run { "found" } else { "cleaned up" },
                root.display()
            );
            if failed > 0 {
                bail!("{failed} path(s) could not be removed");
            }
            Ok(())
        }
        Command::VehicleSim { args } => terrain_vehicle_sim::run(&args),
        Command::TrainGp {
            resolution_m,
            kernel,
            maps,
        } => train_gp(resolution_m, kernel, &maps),
        Command::Stress {
            config,
            camera_hz,
            batch_cells,
            map_cells,
            planners,
            hold_ms,
            spin_probes,
            duration_s,
            background_load,
            sweep,
            out,
        } => {
            let base = config.load()?;
            let points = if sweep {
                terrain_processes::stress::sweep_points(map_cells)
            } else {
                vec![terrain_processes::stress::Point {
                    camera_hz,
                    batch_cells,
                    map_cells,
                }]
            };
            for p in &points {
                // A point the stress test itself refuses is reported by it, naming its option.
                if let Ok((c, _)) = terrain_processes::stress::point_config(&base, p) {
                    let probes = planners as u64;
                    fits(&c, Workload::Stress { probes }, Some(&out), None)?;
                }
            }
            let args = terrain_processes::stress::StressArgs {
                base,
                points,
                planners,
                hold_ms,
                spin: spin_probes,
                duration_s,
                background_load,
                out: out.clone(),
                self_exe: std::env::current_exe().context("locate the terrain-ipp executable")?,
                log_level: cli_log_level.clone(),
            };
            terrain_processes::stress::run_stress(&args)?;
            println!("stress results: {}", out.join("stress.csv").display());
            Ok(())
        }
        Command::Bench {
            config,
            trials,
            methods,
            out,
            jobs,
            seed_base,
            noise,
        } => bench(&config, trials, &methods, out, jobs, seed_base, noise),
    }
}

/// Refuses a config that would not fit this machine's memory or disk, before anything is
/// allocated.
fn fits(
    cfg: &Config,
    workload: Workload,
    run_dir: Option<&Path>,
    state_dir: Option<&Path>,
) -> Result<Footprint> {
    if cfg.mapping.representation != terrain_config::Representation::Dense
        && !matches!(
            workload,
            Workload::Survey { .. } | Workload::Sim | Workload::Mission
        )
    {
        return Err(terrain_mapping::PriorError::NotDense.into());
    }
    Ok(terrain_node::fit::check(cfg, workload, run_dir, state_dir)?)
}

fn fit_summary(f: &Footprint) -> String {
    use terrain_config::footprint::{human, total};
    format!(
        "estimate: memory {} (of which shared memory written {}), shared memory reserved {}, \
         state folder {}, run directory {}",
        human(total(&f.memory)),
        human(total(&f.shared_resident)),
        human(total(&f.shared_memory)),
        human(total(&f.state_dir)),
        human(total(&f.run_dir))
    )
}

fn print_sim_report(r: &terrain_ipp::sim::SimReport) {
    let o = &r.outcome;
    println!(
        "sim {}: seed {}, {} plans, {} captures, {:.1} s flown, {} objective evaluations",
        o.planner.name(),
        o.seed,
        o.plans.len(),
        o.log.metrics.len(),
        o.mission_time_s,
        o.plans.iter().map(|p| p.step.evaluations).sum::<usize>()
    );
    println!(
        "{:<14} {:>10} {:>8} {:>8} {:>8} {:>8}",
        "", "Tr(P)", "RMSE", "WRMSE", "MLL", "WMLL"
    );
    for (label, m) in [("final", &r.final_metrics), ("time-averaged", &r.averaged)] {
        println!(
            "{label:<14} {:>10.3} {:>8.4} {:>8.4} {:>8.3} {:>8.3}",
            m.trace, m.rmse, m.wrmse, m.mll, m.wmll
        );
    }
    println!("run directory: {}", r.out.display());
}

fn print_mission_report(out: &Path) -> Result<()> {
    let path = out.join("summary.json");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("read {}", path.display()))?;
    let s: serde_json::Value = serde_json::from_str(&text)?;
    println!(
        "mission {} ({} clock): seed {}, {} plans, {} captures, {:.1} s flown",
        s["planner"].as_str().unwrap_or("?"),
        s["clock"].as_str().unwrap_or("?"),
        s["seed"],
        s["plans"],
        s["frames"],
        s["mission_time_s"].as_f64().unwrap_or(f64::NAN)
    );
    println!(
        "{:<14} {:>10} {:>8} {:>8} {:>8} {:>8}",
        "", "Tr(P)", "RMSE", "WRMSE", "MLL", "WMLL"
    );
    for (label, key) in [("final", "final"), ("time-averaged", "time_averaged")] {
        let m = &s[key];
        let f = |k: &str| m[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "{label:<14} {:>10.3} {:>8.4} {:>8.4} {:>8.3} {:>8.3}",
            f("trace"),
            f("rmse"),
            f("wrmse"),
            f("mll"),
            f("wmll")
        );
    }
    println!("run directory: {}", out.display());
    Ok(())
}

fn bench(
    config: &ConfigArg,
    trials: usize,
    methods: &str,
    out: PathBuf,
    jobs: Option<usize>,
    seed_base: u64,
    noise: Option<NoiseModel>,
) -> Result<()> {
    use terrain_ipp::bench::{BenchSpec, parse_methods, run_bench};
    if trials == 0 {
        bail!("--trials = 0: must be at least 1");
    }
    if jobs == Some(0) {
        bail!("--jobs = 0: must be at least 1");
    }
    let methods = parse_methods(methods).map_err(|e| anyhow::anyhow!("--methods: {e}"))?;
    let mut cfg = config.load()?;
    if let Some(n) = noise {
        cfg.sensor.noise_model = n;
    }
    cfg.validate()?;
    let jobs = jobs.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let workload = Workload::Bench {
        jobs: jobs.min(trials * methods.len()) as u64,
        runs: (trials * methods.len()) as u64,
    };
    fits(&cfg, workload, Some(&out), None)?;
    let spec = BenchSpec {
        config: cfg,
        trials,
        methods,
        seed_base,
        jobs,
        config_label: config.config.as_ref().map_or_else(
            || "the built-in paper-sim preset".to_string(),
            |p| format!("`{}`", p.display()),
        ),
        out,
    };
    let report = run_bench(&spec, &|line| eprintln!("{line}"))?;
    print!("{}", report.table_md);
    println!(
        "bench: {} run(s) flown, {} reused, {:.1} s; results in {}",
        report.ran,
        report.skipped,
        report.wall_s,
        report.out.display()
    );
    Ok(())
}

fn train_gp(resolution_m: f64, kind: KernelKind, paths: &[PathBuf]) -> Result<()> {
    if !(resolution_m.is_finite() && resolution_m > 0.0) {
        bail!("--resolution-m = {resolution_m}: must be a finite number > 0");
    }
    let mut maps = Vec::new();
    let mut shape: Option<(usize, usize, &Path)> = None;
    for p in paths {
        let a = terrain_sim::io::read_npy(p)?;
        if let Some((r, c, first)) = shape {
            terrain_sim::io::check_field(p, &a, r, c)
                .with_context(|| format!("all maps must have the shape of {}", first.display()))?;
        } else {
            terrain_sim::io::check_field(p, &a, a.rows, a.cols)?;
            shape = Some((a.rows, a.cols, p));
        }
        maps.push(a.data);
    }
    let Some((rows, cols, _)) = shape else {
        bail!("no maps given");
    };
    let grid = terrain_mapping::Grid::new(rows, cols, resolution_m, 0.0, 0.0);
    tracing::info!(
        "fitting {kind} to {} map(s) of {rows} x {cols} cells",
        maps.len()
    );
    let fit = terrain_mapping::gp_train::fit_gp(&grid, &maps, kind, &Default::default())?;
    print!("{}", fit.to_toml());
    Ok(())
}
