//! Typed configuration of a terrain-ipp mission.
//!
//! Every key carries its unit in its name (`resolution_m`, `budget_s`). Files are TOML with unknown
//! keys rejected; [`Config::validate`] adds the cross-field rules serde cannot express. Every error
//! names the key path and the offending value so a user can fix the file from the message alone.
//!
//! The built-in defaults are the `paper-sim` preset (`configs/paper-sim.toml`, embedded at build
//! time), so there is exactly one place where the paper's constants live.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Path, PathBuf};

/// The paper's simulation preset, compiled in as the built-in defaults.
pub const PAPER_SIM_TOML: &str = include_str!("../../../configs/paper-sim.toml");

/// A configuration problem, always naming where it is and what value was found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {reason}")]
    Io { path: String, reason: String },
    #[error("{origin}:{line}:{column}: {table}{key}{message}")]
    Parse {
        origin: String,
        line: usize,
        column: usize,
        /// `in [section] ` prefix when the error sits inside a table.
        table: String,
        /// ``key `section.key`: `` prefix when the error sits on a `key = value` line.
        key: String,
        message: String,
    },
    #[error("config key `{key}` = {value}: {reason}")]
    Invalid {
        key: String,
        value: String,
        reason: String,
    },
}

impl ConfigError {
    fn invalid(key: &str, value: impl fmt::Display, reason: impl Into<String>) -> Self {
        ConfigError::Invalid {
            key: key.to_string(),
            value: value.to_string(),
            reason: reason.into(),
        }
    }
}

/// The whole mission configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub grid: GridConfig,
    pub gp: GpConfig,
    pub sensor: SensorConfig,
    pub ground_truth: GroundTruthConfig,
    pub flight: FlightConfig,
    pub metrics: MetricsConfig,
    pub planning: PlanningConfig,
    pub cmaes: CmaesConfig,
    pub coverage: CoverageConfig,
    /// The interior-point baseline; absent: the paper preset's values.
    #[serde(default)]
    pub ip: IpConfig,
    /// The Bayesian-optimisation baseline; absent: the paper preset's values.
    #[serde(default)]
    pub bo: BoConfig,
    /// The RIG-tree baseline; absent: the paper preset's values.
    #[serde(default)]
    pub rig_tree: RigTreeConfig,
    /// The multi-process pipeline (`terrain-ipp mission`); all keys optional.
    #[serde(default)]
    pub pipeline: PipelineConfig,
}

/// Process roles of the pipeline, the keys of `pipeline.commands`.
pub const PROCESS_ROLES: &[&str] = &["ingest", "fusion", "planner", "executor", "recorder"];

/// The pipeline's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// How long each process sleeps between polls of its services, milliseconds.
    #[serde(default = "default_poll_ms")]
    pub poll_ms: f64,
    /// How long the launcher and the executor wait for every process to come up, seconds.
    #[serde(default = "default_startup_timeout_s")]
    pub startup_timeout_s: f64,
    /// Replacement command lines by role (`planner = ["my-planner", "--fast"]`); the launcher
    /// appends the standard arguments (`--config`, `--domain`, `--seed`, ...). Absent roles run
    /// the built-in process.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub commands: std::collections::BTreeMap<String, Vec<String>>,
    /// What the launcher does when a process dies: restart it (with back-off) or abort.
    #[serde(default)]
    pub on_crash: CrashPolicy,
    /// Restarts allowed per process and mission before the launcher gives up.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// Back-off before the first restart of a process, ms; doubles with every further one.
    #[serde(default = "default_restart_backoff_ms")]
    pub restart_backoff_ms: f64,
    /// Fusion writes a checkpoint of mean and covariance every this many fused frames (and at
    /// the end); between checkpoints its journal holds every accepted batch.
    #[serde(default = "default_checkpoint_every")]
    pub checkpoint_every: u64,
    /// fsync every durable record before it is acknowledged and every checkpoint before it
    /// replaces the last: survives power loss, not only a process crash (which the page cache
    /// already survives). Off by default: an fsync waits for the file system's journal, which
    /// carries every other process's dirty data too (seconds under a parallel build here).
    #[serde(default)]
    pub fsync: bool,
    /// How long fusion holds later frames while waiting for a missing one before it skips it.
    #[serde(default = "default_gap_timeout_s")]
    pub gap_timeout_s: f64,
    /// How long a supervised process stays after the mission's end for a restarted recorder to
    /// catch up, unless the recorder reports FINISHED first.
    #[serde(default = "default_linger_s")]
    pub linger_s: f64,
}

/// The launcher's answer to a dead process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CrashPolicy {
    /// Restart it with back-off; the process restores its state from its state directory.
    #[default]
    Restart,
    /// Stop the mission, naming the process.
    Abort,
}

fn default_max_restarts() -> u32 {
    5
}

fn default_restart_backoff_ms() -> f64 {
    100.0
}

fn default_checkpoint_every() -> u64 {
    20
}

fn default_gap_timeout_s() -> f64 {
    10.0
}

fn default_linger_s() -> f64 {
    30.0
}

fn default_poll_ms() -> f64 {
    1.0
}

fn default_startup_timeout_s() -> f64 {
    60.0
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            poll_ms: default_poll_ms(),
            startup_timeout_s: default_startup_timeout_s(),
            commands: Default::default(),
            on_crash: CrashPolicy::default(),
            max_restarts: default_max_restarts(),
            restart_backoff_ms: default_restart_backoff_ms(),
            checkpoint_every: default_checkpoint_every(),
            fsync: false,
            gap_timeout_s: default_gap_timeout_s(),
            linger_s: default_linger_s(),
        }
    }
}

/// Regular grid over the field. Cells are row-major (`index = row * cols + col`); columns run
/// along +x (east), rows along +y (north), cell (0, 0) sits at the lowest x and y.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridConfig {
    pub rows: usize,
    pub cols: usize,
    pub resolution_m: f64,
    /// World x of the centre of cell (row 0, col 0).
    pub origin_x_m: f64,
    /// World y of the centre of cell (row 0, col 0).
    pub origin_y_m: f64,
}

/// Covariance function of the GP prior.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum KernelKind {
    Matern32,
    Matern52,
    SquaredExponential,
}

impl fmt::Display for KernelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            KernelKind::Matern32 => "matern32",
            KernelKind::Matern52 => "matern52",
            KernelKind::SquaredExponential => "squared-exponential",
        })
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GpConfig {
    pub kernel: KernelKind,
    pub length_scale_m: f64,
    pub signal_variance: f64,
    /// Pseudo-observation noise sigma_n^2 of Eq. (gp_cov).
    pub noise_variance: f64,
    /// Constant prior mean of every cell.
    pub prior_mean: f64,
    /// Resolution of the training inputs X when it differs from the map's (the paper's footnote).
    /// Absent: X* = X.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training_resolution_m: Option<f64>,
}

/// How the simulated camera draws its noise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum NoiseModel {
    /// Standard deviation = sqrt(variance): what the filter assumes.
    Correct,
    /// The authors' simulator: the variance used as the standard deviation.
    AuthorsBug,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// sigma^2(h) = noise_a * (1 - exp(-noise_b_per_m * h)).
    pub noise_a: f64,
    pub noise_b_per_m: f64,
    /// Full field-of-view angle along x (columns).
    pub fov_x_deg: f64,
    /// Full field-of-view angle along y (rows).
    pub fov_y_deg: f64,
    pub noise_model: NoiseModel,
    /// Resolution envelopes, lowest altitude first. Empty: full resolution at every altitude.
    #[serde(default)]
    pub envelopes: Vec<EnvelopeConfig>,
}

/// Above `above_altitude_m` one measurement averages a `downsample` x `downsample` block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvelopeConfig {
    pub above_altitude_m: f64,
    pub downsample: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GroundTruthSource {
    /// The authors' generator: disk moving average of white noise, min-max normalised.
    RandomField,
    /// A rows x cols array of f64 or f32 in a `.npy` file.
    Npy,
    /// A grayscale (or RGB, converted by luma) PNG of rows x cols pixels, scaled to [0, 1];
    /// the top image row is the map's northmost row.
    Png,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundTruthConfig {
    pub source: GroundTruthSource,
    /// Disk radii the random field draws from, one per seed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cluster_radii_cells: Vec<usize>,
    /// File for the `npy` and `png` sources; relative paths resolve against the config file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<PathBuf>,
}

/// The flight: where it starts, what it may spend, where it may go, how often it captures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlightConfig {
    pub start_x_m: f64,
    pub start_y_m: f64,
    pub start_altitude_m: f64,
    pub budget_s: f64,
    pub camera_rate_hz: f64,
    pub x_min_m: f64,
    pub x_max_m: f64,
    pub y_min_m: f64,
    pub y_max_m: f64,
    pub altitude_min_m: f64,
    pub altitude_max_m: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsConfig {
    /// Cells whose mean is >= this are "interesting" (mu_th); the thresholded trace sums only them.
    pub interesting_threshold: f64,
}

/// The informative objective's form.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObjectiveForm {
    /// gain / max(T, 1/f).
    Rate,
    /// gain * e^(-lambda T).
    Exponential,
}

/// Trajectories, the objective and the lattice (Sections V-A, V-B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanningConfig {
    /// N control waypoints per plan, the UAV's position included.
    pub control_points: usize,
    /// Reference speed and acceleration of the segment-time heuristic.
    pub max_speed_mps: f64,
    pub max_accel_mps2: f64,
    /// Coefficients per polynomial segment (12 = degree 11, the paper's "order 12").
    pub polynomial_coeffs: usize,
    /// Minimised derivative: 2 = acceleration (the authors' code), 4 = snap (the paper's text).
    pub minimised_derivative: usize,
    /// Plans with more measurements are rejected.
    pub max_measurements: usize,
    pub objective: ObjectiveForm,
    /// lambda of the exponential form.
    pub exponential_lambda_per_s: f64,
    /// Count only cells whose mean is >= metrics.interesting_threshold in the objective.
    pub use_threshold: bool,
    /// The lattice search scores the thresholded trace too (the authors' search used the full trace).
    pub lattice_uses_threshold: bool,
    /// Fly the lattice solution when the refiner's result scores lower (a deviation; absent:
    /// false, the authors flew what the optimiser returned).
    #[serde(default)]
    pub never_worse_than_lattice: bool,
    /// Lattice levels; the point count falls linearly from `lattice_points_lowest` to 1.
    pub lattice_altitudes_m: Vec<f64>,
    pub lattice_points_lowest: usize,
    /// Spacing of the samples that keep a plan inside the flight bounds.
    pub bounds_check_dt_s: f64,
    /// Arithmetic of the planner's gain evaluations.
    pub objective_precision: Precision,
}

/// Floating-point precision of the planner's objective.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    F64,
    F32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CmaesConfig {
    pub population: usize,
    pub max_iterations: usize,
    /// Initial step sizes per waypoint coordinate.
    pub step_xy_m: f64,
    pub step_altitude_m: f64,
    /// Threads evaluating a population (0: all cores).
    pub threads: usize,
    /// Which point of the search a replan flies; absent: `last-generation`, as the authors ran.
    #[serde(default)]
    pub result: CmaesResult,
}

/// The point a CMA-ES replan returns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CmaesResult {
    /// What MATLAB `cmaes.m` returns as `xmin` and the authors flew: the last generation's best
    /// point, or the final mean (projected into the bounds, one more evaluation) if it scores
    /// higher.
    #[default]
    LastGeneration,
    /// The best point evaluated in the whole search (a deviation). It never scores lower than
    /// `last-generation` in one replan, but over a mission that is not better (README).
    BestEvaluated,
}

/// How the lawnmower's waypoints are laid out.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CoverageLayout {
    /// The authors' `GP_coverage.m` of the IROS runs (flourish_ipp 5f5a181), in cell units: the
    /// first waypoint half a footprint edge (in whole cells, as the sensor model rounds it) in
    /// from the map's corner, legs along y of four equal steps spanning the map less one edge,
    /// legs one edge apart in x. With the paper's map and 0.78 m/s it reproduces Table I's
    /// time-averaged coverage Tr(P) (165.10 against 165.121). The paper preset's choice.
    Cells,
    /// The authors' later `GP_coverage.m` (5bdcc48), in metres from the exact footprint: the
    /// first waypoint half a footprint in from the flight bounds' corner, waypoints every half
    /// footprint along a leg, legs one footprint apart (or the configured spacings). The default
    /// when the key is absent, so files written before the key existed keep their meaning.
    #[default]
    Metres,
}

/// The lawnmower baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoverageConfig {
    pub altitude_m: f64,
    /// Waypoint layout; absent: `metres` (what this project flew before the key existed).
    #[serde(default)]
    pub layout: CoverageLayout,
    /// Reference speed; absent: the speed at which the pattern takes the whole budget.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_mps: Option<f64>,
    /// Distance between legs (`metres` layout only); absent: one footprint width.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub leg_spacing_m: Option<f64>,
    /// Distance between waypoints along a leg (`metres` layout only); absent: half a footprint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waypoint_spacing_m: Option<f64>,
}

/// The interior-point baseline (`--planner ip`): refines the lattice solution by a log-barrier
/// method with forward finite differences and a dense BFGS Hessian (the paper's `fmincon`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IpConfig {
    /// Objective evaluations per replan, line-search trials and finite-difference probes
    /// included (a hard limit; the method may stop earlier when it converges).
    pub max_evaluations: usize,
    /// Relative finite-difference step; absent: `fmincon`'s sqrt(machine epsilon).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fd_step: Option<f64>,
    /// Arithmetic of IP's objective evaluations; absent: `planning.objective_precision`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub objective_precision: Option<Precision>,
}

impl Default for IpConfig {
    /// The paper preset: as many evaluations as CMA-ES's 25 x 45, f64 gains.
    fn default() -> Self {
        Self {
            max_evaluations: 1125,
            fd_step: None,
            objective_precision: Some(Precision::F64),
        }
    }
}

/// What the time weighting of BO's expected improvement divides by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BoCost {
    /// The number of captures the candidate predicts (what an evaluation's time grows with):
    /// deterministic, so a mission repeats exactly.
    Captures,
    /// Every evaluation costs 1: plain expected improvement.
    Unit,
}

/// The Bayesian-optimisation baseline (`--planner bo`): a GP surrogate over the waypoint
/// coordinates, time-weighted expected improvement, started from the lattice solution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoConfig {
    /// Objective evaluations per replan (the lattice solution and the initial design included);
    /// one more checks the surrogate's optimum.
    pub max_evaluations: usize,
    /// Latin-hypercube points after the lattice solution; less than `max_evaluations`.
    pub initial_points: usize,
    /// Cost model of the time weighting.
    pub cost: BoCost,
}

impl Default for BoConfig {
    /// The paper preset: 60 evaluations, 4 seed points, captures as the cost.
    fn default() -> Self {
        Self {
            max_evaluations: 60,
            initial_points: 4,
            cost: BoCost::Captures,
        }
    }
}

/// Which open nodes near a new sample get a child in the RIG-tree.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RigTreeExpansion {
    /// Only the nearest open node (what the authors' code ran): one evaluation per iteration.
    NearestOnly,
    /// Every open node within the near radius (Hollinger and Sukhatme's algorithm).
    EveryNear,
}

/// The RIG-tree baseline (`--planner rig-tree`): a tree grown from the UAV's position each
/// replan, its best root path flown, then a new tree from where it ends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigTreeConfig {
    /// Sampling iterations per tree.
    pub iterations: usize,
    /// Longest edge.
    pub steer_step_m: f64,
    /// The near radius of a tree of n nodes is this times (ln(n + 1) / n + 1).
    pub near_radius_scale_m: f64,
    /// lambda of RIG-tree's objective gain * e^(-lambda T).
    pub lambda_per_s: f64,
    pub expansion: RigTreeExpansion,
    /// Stop growing a tree after this many evaluations; absent: no limit.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_evaluations: Option<usize>,
}

impl Default for RigTreeConfig {
    /// The paper preset: 500 iterations, 10 m steps, the authors' radius (50 / 3) m, lambda 0.01,
    /// the authors' nearest-only expansion.
    fn default() -> Self {
        Self {
            iterations: 500,
            steer_step_m: 10.0,
            near_radius_scale_m: 50.0 / 3.0,
            lambda_per_s: 0.01,
            expansion: RigTreeExpansion::NearestOnly,
            max_evaluations: None,
        }
    }
}

impl Default for Config {
    fn default() -> Self {
        Self::paper_sim()
    }
}

impl Config {
    /// The built-in defaults: the paper's simulation set-up.
    pub fn paper_sim() -> Self {
        match Self::from_toml_str(PAPER_SIM_TOML, "<built-in paper-sim>") {
            Ok(config) => config,
            // The preset is compiled in and covered by tests; failing here is a build defect.
            Err(e) => panic!("built-in paper-sim preset is invalid: {e}"),
        }
    }

    /// Reads, parses and validates a config file. Relative ground-truth paths resolve against the
    /// file's folder.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        let mut config = Self::from_toml_str(&text, &path.display().to_string())?;
        if let Some(p) = config.ground_truth.path.as_mut()
            && p.is_relative()
            && let Some(dir) = path.parent()
        {
            *p = dir.join(&*p);
        }
        Ok(config)
    }

    /// Parses and validates TOML text; `origin` names the text in error messages.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let config: Config = toml::from_str(text).map_err(|e| parse_error(&e, text, origin))?;
        config.validate()?;
        Ok(config)
    }

    /// The resolved config as TOML (every key, defaults filled in).
    pub fn to_toml_string(&self) -> String {
        match toml::to_string_pretty(self) {
            Ok(s) => s,
            // Every field is a plain number, string, list or table: serialisation cannot fail.
            Err(e) => panic!("config serialisation failed: {e}"),
        }
    }

    /// Number of map cells.
    pub fn cells(&self) -> usize {
        self.grid.rows * self.grid.cols
    }

    /// Cross-field and range rules.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let pl = &self.pipeline;
        if !(pl.poll_ms > 0.0 && pl.poll_ms <= 1000.0) {
            return Err(ConfigError::invalid(
                "pipeline.poll_ms",
                pl.poll_ms,
                "must be in (0, 1000] milliseconds",
            ));
        }
        positive("pipeline.startup_timeout_s", pl.startup_timeout_s)?;
        if !(pl.restart_backoff_ms.is_finite() && (0.0..=60_000.0).contains(&pl.restart_backoff_ms))
        {
            return Err(ConfigError::invalid(
                "pipeline.restart_backoff_ms",
                pl.restart_backoff_ms,
                "must be in [0, 60000] milliseconds",
            ));
        }
        positive_count("pipeline.checkpoint_every", pl.checkpoint_every as usize)?;
        positive("pipeline.gap_timeout_s", pl.gap_timeout_s)?;
        positive("pipeline.linger_s", pl.linger_s)?;
        for (role, cmd) in &pl.commands {
            if !PROCESS_ROLES.contains(&role.as_str()) {
                return Err(ConfigError::invalid(
                    &format!("pipeline.commands.{role}"),
                    format!("{cmd:?}"),
                    "unknown process; expected one of ingest, fusion, planner, executor, recorder",
                ));
            }
            if cmd.first().is_none_or(|c| c.trim().is_empty()) {
                return Err(ConfigError::invalid(
                    &format!("pipeline.commands.{role}"),
                    format!("{cmd:?}"),
                    "must name a program",
                ));
            }
        }
        let g = &self.grid;
        positive_count("grid.rows", g.rows)?;
        positive_count("grid.cols", g.cols)?;
        // The fusion stores the n x n covariance: n^2 f64 must be addressable at all.
        if g.rows
            .checked_mul(g.cols)
            .and_then(|n| n.checked_mul(n))
            .and_then(|n2| n2.checked_mul(std::mem::size_of::<f64>()))
            .is_none_or(|bytes| bytes > isize::MAX as usize)
        {
            return Err(ConfigError::invalid(
                "grid.rows",
                g.rows,
                format!(
                    "with `grid.cols` = {} the map's n x n covariance cannot be stored",
                    g.cols
                ),
            ));
        }
        positive("grid.resolution_m", g.resolution_m)?;
        finite("grid.origin_x_m", g.origin_x_m)?;
        finite("grid.origin_y_m", g.origin_y_m)?;

        let gp = &self.gp;
        positive("gp.length_scale_m", gp.length_scale_m)?;
        positive("gp.signal_variance", gp.signal_variance)?;
        positive("gp.noise_variance", gp.noise_variance)?;
        finite("gp.prior_mean", gp.prior_mean)?;
        if let Some(r) = gp.training_resolution_m {
            positive("gp.training_resolution_m", r)?;
            let extent = g.resolution_m * g.rows.max(g.cols) as f64;
            if r > extent {
                return Err(ConfigError::invalid(
                    "gp.training_resolution_m",
                    r,
                    format!("coarser than the whole map ({extent} m)"),
                ));
            }
        }

        let s = &self.sensor;
        positive("sensor.noise_a", s.noise_a)?;
        positive("sensor.noise_b_per_m", s.noise_b_per_m)?;
        for (key, v) in [
            ("sensor.fov_x_deg", s.fov_x_deg),
            ("sensor.fov_y_deg", s.fov_y_deg),
        ] {
            if !(v.is_finite() && v > 0.0 && v < 180.0) {
                return Err(ConfigError::invalid(key, v, "must be in (0, 180) degrees"));
            }
        }
        let mut last: Option<&EnvelopeConfig> = None;
        for (i, e) in s.envelopes.iter().enumerate() {
            let key = format!("sensor.envelopes[{i}]");
            if !(e.above_altitude_m.is_finite() && e.above_altitude_m >= 0.0) {
                return Err(ConfigError::invalid(
                    &format!("{key}.above_altitude_m"),
                    e.above_altitude_m,
                    "must be a finite altitude >= 0",
                ));
            }
            if e.downsample < 2 {
                return Err(ConfigError::invalid(
                    &format!("{key}.downsample"),
                    e.downsample,
                    "must be >= 2 (1 is full resolution, which needs no envelope)",
                ));
            }
            if let Some(prev) = last {
                if e.above_altitude_m <= prev.above_altitude_m {
                    return Err(ConfigError::invalid(
                        &format!("{key}.above_altitude_m"),
                        e.above_altitude_m,
                        format!(
                            "envelopes must be listed by increasing altitude (previous: {})",
                            prev.above_altitude_m
                        ),
                    ));
                }
                if e.downsample <= prev.downsample {
                    return Err(ConfigError::invalid(
                        &format!("{key}.downsample"),
                        e.downsample,
                        format!(
                            "a higher envelope must downsample more (previous: {})",
                            prev.downsample
                        ),
                    ));
                }
            }
            last = Some(e);
        }

        let gt = &self.ground_truth;
        match gt.source {
            GroundTruthSource::RandomField => {
                if gt.cluster_radii_cells.is_empty() {
                    return Err(ConfigError::invalid(
                        "ground_truth.cluster_radii_cells",
                        "[]",
                        "the random-field source needs at least one radius",
                    ));
                }
                if let Some(i) = gt.cluster_radii_cells.iter().position(|&r| r == 0) {
                    return Err(ConfigError::invalid(
                        &format!("ground_truth.cluster_radii_cells[{i}]"),
                        gt.cluster_radii_cells[i],
                        "radii must be >= 1 cell",
                    ));
                }
            }
            GroundTruthSource::Npy | GroundTruthSource::Png => {
                if gt.path.is_none() {
                    return Err(ConfigError::invalid(
                        "ground_truth.path",
                        "(missing)",
                        format!(
                            "required for source = \"{}\"",
                            if gt.source == GroundTruthSource::Npy {
                                "npy"
                            } else {
                                "png"
                            }
                        ),
                    ));
                }
            }
        }

        let f = &self.flight;
        positive("flight.budget_s", f.budget_s)?;
        positive("flight.camera_rate_hz", f.camera_rate_hz)?;
        ordered("flight.x_min_m", f.x_min_m, "flight.x_max_m", f.x_max_m)?;
        ordered("flight.y_min_m", f.y_min_m, "flight.y_max_m", f.y_max_m)?;
        ordered(
            "flight.altitude_min_m",
            f.altitude_min_m,
            "flight.altitude_max_m",
            f.altitude_max_m,
        )?;
        if f.altitude_min_m <= 0.0 {
            return Err(ConfigError::invalid(
                "flight.altitude_min_m",
                f.altitude_min_m,
                "must be > 0 (the camera needs height above the ground)",
            ));
        }
        within(
            "flight.start_x_m",
            f.start_x_m,
            ["flight.x_min_m", "flight.x_max_m"],
            f.x_min_m,
            f.x_max_m,
        )?;
        within(
            "flight.start_y_m",
            f.start_y_m,
            ["flight.y_min_m", "flight.y_max_m"],
            f.y_min_m,
            f.y_max_m,
        )?;
        within(
            "flight.start_altitude_m",
            f.start_altitude_m,
            ALTITUDE_KEYS,
            f.altitude_min_m,
            f.altitude_max_m,
        )?;

        finite(
            "metrics.interesting_threshold",
            self.metrics.interesting_threshold,
        )?;
        self.validate_planning()
    }

    fn validate_planning(&self) -> Result<(), ConfigError> {
        let p = &self.planning;
        if p.control_points < 2 {
            return Err(ConfigError::invalid(
                "planning.control_points",
                p.control_points,
                "must be >= 2 (the UAV's position and at least one waypoint)",
            ));
        }
        positive("planning.max_speed_mps", p.max_speed_mps)?;
        positive("planning.max_accel_mps2", p.max_accel_mps2)?;
        if !(1..=6).contains(&p.minimised_derivative) {
            return Err(ConfigError::invalid(
                "planning.minimised_derivative",
                p.minimised_derivative,
                "must be 1..=6 (2 = acceleration, 4 = snap)",
            ));
        }
        if !p.polynomial_coeffs.is_multiple_of(2)
            || p.polynomial_coeffs < 2 * p.minimised_derivative
            || p.polynomial_coeffs > 14
        {
            return Err(ConfigError::invalid(
                "planning.polynomial_coeffs",
                p.polynomial_coeffs,
                format!(
                    "must be even, >= 2 x minimised_derivative ({}) and <= 14",
                    2 * p.minimised_derivative
                ),
            ));
        }
        positive_count("planning.max_measurements", p.max_measurements)?;
        if !(p.exponential_lambda_per_s.is_finite() && p.exponential_lambda_per_s >= 0.0) {
            return Err(ConfigError::invalid(
                "planning.exponential_lambda_per_s",
                p.exponential_lambda_per_s,
                "must be a finite number >= 0",
            ));
        }
        if p.lattice_altitudes_m.is_empty() {
            return Err(ConfigError::invalid(
                "planning.lattice_altitudes_m",
                "[]",
                "needs at least one level",
            ));
        }
        let f = &self.flight;
        for (i, &h) in p.lattice_altitudes_m.iter().enumerate() {
            if !(h.is_finite() && h >= f.altitude_min_m && h <= f.altitude_max_m) {
                return Err(ConfigError::invalid(
                    &format!("planning.lattice_altitudes_m[{i}]"),
                    h,
                    format!(
                        "must lie within the flight altitudes [{}, {}]",
                        f.altitude_min_m, f.altitude_max_m
                    ),
                ));
            }
        }
        positive_count("planning.lattice_points_lowest", p.lattice_points_lowest)?;
        positive("planning.bounds_check_dt_s", p.bounds_check_dt_s)?;

        let c = &self.cmaes;
        if c.population < 2 {
            return Err(ConfigError::invalid(
                "cmaes.population",
                c.population,
                "must be >= 2",
            ));
        }
        positive_count("cmaes.max_iterations", c.max_iterations)?;
        positive("cmaes.step_xy_m", c.step_xy_m)?;
        positive("cmaes.step_altitude_m", c.step_altitude_m)?;

        let cov = &self.coverage;
        within(
            "coverage.altitude_m",
            cov.altitude_m,
            ALTITUDE_KEYS,
            f.altitude_min_m,
            f.altitude_max_m,
        )?;
        for (key, v) in [
            ("coverage.speed_mps", cov.speed_mps),
            ("coverage.leg_spacing_m", cov.leg_spacing_m),
            ("coverage.waypoint_spacing_m", cov.waypoint_spacing_m),
        ] {
            if let Some(v) = v {
                positive(key, v)?;
            }
        }
        if cov.layout == CoverageLayout::Cells {
            for (key, v) in [
                ("coverage.leg_spacing_m", cov.leg_spacing_m),
                ("coverage.waypoint_spacing_m", cov.waypoint_spacing_m),
            ] {
                if let Some(v) = v {
                    return Err(ConfigError::invalid(
                        key,
                        v,
                        "applies only to coverage.layout = \"metres\" (the \"cells\" layout \
                         derives its spacings from the footprint in cells)",
                    ));
                }
            }
        }
        self.validate_baselines()
    }

    fn validate_baselines(&self) -> Result<(), ConfigError> {
        let ip = &self.ip;
        positive_count("ip.max_evaluations", ip.max_evaluations)?;
        if let Some(h) = ip.fd_step
            && !(h.is_finite() && h > 0.0 && h < 1.0)
        {
            return Err(ConfigError::invalid(
                "ip.fd_step",
                h,
                "must be in (0, 1) (relative to max(|x|, 1))",
            ));
        }

        let bo = &self.bo;
        if bo.max_evaluations < 2 {
            return Err(ConfigError::invalid(
                "bo.max_evaluations",
                bo.max_evaluations,
                "must be >= 2 (the lattice solution and at least one more point)",
            ));
        }
        if bo.initial_points >= bo.max_evaluations {
            return Err(ConfigError::invalid(
                "bo.initial_points",
                bo.initial_points,
                format!(
                    "must be less than `bo.max_evaluations` = {} (the lattice solution is evaluated too)",
                    bo.max_evaluations
                ),
            ));
        }

        let r = &self.rig_tree;
        positive_count("rig_tree.iterations", r.iterations)?;
        positive("rig_tree.steer_step_m", r.steer_step_m)?;
        positive("rig_tree.near_radius_scale_m", r.near_radius_scale_m)?;
        if !(r.lambda_per_s.is_finite() && r.lambda_per_s >= 0.0) {
            return Err(ConfigError::invalid(
                "rig_tree.lambda_per_s",
                r.lambda_per_s,
                "must be a finite number >= 0",
            ));
        }
        if let Some(n) = r.max_evaluations {
            positive_count("rig_tree.max_evaluations", n)?;
        }
        Ok(())
    }
}

fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(key, v, "must be a finite number > 0"))
    }
}

fn positive_count(key: &str, v: usize) -> Result<(), ConfigError> {
    if v > 0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(key, v, "must be >= 1"))
    }
}

fn finite(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::invalid(key, v, "must be a finite number"))
    }
}

fn ordered(lo_key: &str, lo: f64, hi_key: &str, hi: f64) -> Result<(), ConfigError> {
    finite(lo_key, lo)?;
    finite(hi_key, hi)?;
    if lo < hi {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            lo_key,
            lo,
            format!("must be below `{hi_key}` = {hi}"),
        ))
    }
}

const ALTITUDE_KEYS: [&str; 2] = ["flight.altitude_min_m", "flight.altitude_max_m"];

fn within(key: &str, v: f64, bounds: [&str; 2], lo: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            key,
            v,
            format!(
                "must lie within the flight bounds [{lo}, {hi}] (`{}`, `{}`)",
                bounds[0], bounds[1]
            ),
        ))
    }
}

/// Turns a toml error into one line: file, line, column, the enclosing `[table]`, the message.
fn parse_error(e: &toml::de::Error, text: &str, origin: &str) -> ConfigError {
    let (line, column, table, key) = match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let line_start = before.rfind('\n').map_or(0, |i| i + 1);
            let column = before.len() - line_start + 1;
            // The enclosing table: the error's own line when it is a `[table]` header (a
            // missing key is reported there), else the nearest header above it.
            let line_text = text[line_start..].lines().next().unwrap_or("");
            let header = std::iter::once(line_text)
                .chain(before[..line_start].lines().rev())
                .map(str::trim)
                .find(|l| l.starts_with('['))
                .map(|l| l.split('#').next().unwrap_or(l).trim());
            let table = header.map(|h| format!("in {h} ")).unwrap_or_default();
            // The key of the `key = value` line the error points into, under its table; an
            // array of tables gets the index of its entry.
            let key = line_text
                .split_once('=')
                .map(|(k, _)| k.trim())
                .filter(|k| {
                    !k.is_empty()
                        && !k.starts_with('[')
                        && !k.starts_with('#')
                        && k.chars()
                            .all(|c| c.is_ascii_alphanumeric() || "_-.\"'".contains(c))
                })
                .map(|k| match header {
                    Some(h) if h.starts_with("[[") => {
                        let index = before[..line_start]
                            .lines()
                            .filter(|l| l.trim().split('#').next().unwrap_or("").trim() == h)
                            .count()
                            .saturating_sub(1);
                        let name = h.trim_matches(|c| c == '[' || c == ']').trim();
                        format!("key `{name}[{index}].{k}`: ")
                    }
                    Some(h) => {
                        let name = h.trim_matches(|c| c == '[' || c == ']').trim();
                        format!("key `{name}.{k}`: ")
                    }
                    None => format!("key `{k}`: "),
                })
                .unwrap_or_default();
            (line, column, table, key)
        }
        None => (0, 0, String::new(), String::new()),
    };
    ConfigError::Parse {
        origin: origin.to_string(),
        line,
        column,
        table,
        key,
        message: e.message().trim().replace('\n', " "),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const QUICK_FOR_TESTS: &str = include_str!("../../../configs/quick.toml");

    fn with(edit: impl Fn(&str) -> String) -> Result<Config, ConfigError> {
        Config::from_toml_str(&edit(PAPER_SIM_TOML), "test.toml")
    }

    #[test]
    fn paper_preset_parses_and_round_trips() {
        let c = Config::paper_sim();
        assert_eq!(c.cells(), 1600);
        let again = Config::from_toml_str(&c.to_toml_string(), "round-trip").unwrap();
        assert_eq!(c, again);
    }

    #[test]
    fn unknown_key_names_table_and_key() {
        let e = with(|t| t.replace("[sensor]\n", "[sensor]\nfov_z_deg = 3.0\n")).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("fov_z_deg"), "{msg}");
        assert!(msg.contains("[sensor]"), "{msg}");
        assert!(msg.starts_with("test.toml:"), "{msg}");
    }

    #[test]
    fn negative_resolution_is_rejected_with_key_and_value() {
        let e = with(|t| t.replace("resolution_m = 0.75", "resolution_m = -0.75")).unwrap_err();
        assert_eq!(
            e.to_string(),
            "config key `grid.resolution_m` = -0.75: must be a finite number > 0"
        );
    }

    #[test]
    fn pipeline_keys_are_checked() {
        let e = with(|t| t.replace("poll_ms = 1.0", "poll_ms = 0.0")).unwrap_err();
        assert!(e.to_string().contains("`pipeline.poll_ms` = 0"), "{e}");
        let e = with(|t| format!("{t}\n[pipeline.commands]\nmapper = [\"x\"]\n")).unwrap_err();
        assert!(e.to_string().contains("`pipeline.commands.mapper`"), "{e}");
        let e = with(|t| format!("{t}\n[pipeline.commands]\nplanner = []\n")).unwrap_err();
        assert!(e.to_string().contains("must name a program"), "{e}");
        let c =
            with(|t| format!("{t}\n[pipeline.commands]\nplanner = [\"my-planner\", \"--fast\"]\n"))
                .unwrap();
        assert_eq!(c.pipeline.commands["planner"], ["my-planner", "--fast"]);
        // Configs without a [pipeline] table get the defaults.
        let quick = Config::from_toml_str(QUICK_FOR_TESTS, "quick").unwrap();
        assert_eq!(quick.pipeline, PipelineConfig::default());
    }

    #[test]
    fn baseline_tables_default_parse_and_are_checked() {
        // Configs without the baseline tables get the paper's values.
        let quick = Config::from_toml_str(QUICK_FOR_TESTS, "quick").unwrap();
        let paper = Config::paper_sim();
        assert_eq!(paper.ip, IpConfig::default());
        assert_eq!(paper.bo, BoConfig::default());
        assert_eq!(paper.rig_tree, RigTreeConfig::default());
        assert_eq!(paper.bo.max_evaluations, 60);
        assert_eq!(paper.rig_tree.iterations, 500);
        assert!(quick.rig_tree.iterations < 500);
        let without = PAPER_SIM_TOML.split("\n[ip]").next().unwrap().to_string();
        let c = Config::from_toml_str(&without, "no-baselines").unwrap();
        assert_eq!(c.ip, IpConfig::default());
        assert_eq!(c.rig_tree, RigTreeConfig::default());
        // A partial table keeps the defaults of the keys it leaves out.
        let c = Config::from_toml_str(&format!("{without}\n[bo]\nmax_evaluations = 20\n"), "bo")
            .unwrap();
        assert_eq!(c.bo.max_evaluations, 20);
        assert_eq!(c.bo.initial_points, BoConfig::default().initial_points);

        let bad = |table: &str, want: &str| {
            let e = Config::from_toml_str(&format!("{without}\n{table}\n"), "bad").unwrap_err();
            assert!(e.to_string().contains(want), "{e}");
        };
        bad("[ip]\nmax_evaluations = 0", "`ip.max_evaluations` = 0");
        bad("[ip]\nfd_step = 2.0", "`ip.fd_step` = 2");
        bad("[bo]\nmax_evaluations = 1", "`bo.max_evaluations` = 1");
        bad(
            "[bo]\nmax_evaluations = 5\ninitial_points = 5",
            "`bo.initial_points` = 5",
        );
        bad("[bo]\ncost = \"wall\"", "unknown variant `wall`");
        bad("[rig_tree]\niterations = 0", "`rig_tree.iterations` = 0");
        bad(
            "[rig_tree]\nsteer_step_m = -1.0",
            "`rig_tree.steer_step_m` = -1",
        );
        bad(
            "[rig_tree]\nlambda_per_s = -0.5",
            "`rig_tree.lambda_per_s` = -0.5",
        );
        bad(
            "[rig_tree]\nmax_evaluations = 0",
            "`rig_tree.max_evaluations` = 0",
        );
        bad("[rig_tree]\nexpansion = \"all\"", "unknown variant `all`");
        bad("[rig_tree]\nbranches = 3", "branches");
    }

    #[test]
    fn the_cmaes_result_is_read_and_defaults_to_the_authors_choice() {
        assert_eq!(
            Config::paper_sim().cmaes.result,
            CmaesResult::LastGeneration
        );
        let c = with(|t| {
            t.replace(
                "result = \"last-generation\"",
                "result = \"best-evaluated\"",
            )
        })
        .unwrap();
        assert_eq!(c.cmaes.result, CmaesResult::BestEvaluated);
        let c = with(|t| t.replace("result = \"last-generation\"\n", "")).unwrap();
        assert_eq!(c.cmaes.result, CmaesResult::LastGeneration);
        let e =
            with(|t| t.replace("result = \"last-generation\"", "result = \"best\"")).unwrap_err();
        assert!(e.to_string().contains("unknown variant `best`"), "{e}");
    }

    #[test]
    fn the_lattice_fallback_is_read_and_defaults_to_the_authors_choice() {
        assert!(!Config::paper_sim().planning.never_worse_than_lattice);
        let key = "never_worse_than_lattice = false";
        let c = with(|t| t.replace(key, "never_worse_than_lattice = true")).unwrap();
        assert!(c.planning.never_worse_than_lattice);
        let c = with(|t| t.replace(&format!("{key}\n"), "")).unwrap();
        assert!(!c.planning.never_worse_than_lattice);
        let e = with(|t| t.replace(key, "never_worse_than_lattice = \"yes\"")).unwrap_err();
        assert!(e.to_string().contains("never_worse_than_lattice"), "{e}");
    }

    #[test]
    fn coverage_layout_is_read_absent_means_metres_and_spacings_need_metres() {
        let c = Config::paper_sim();
        assert_eq!(c.coverage.layout, CoverageLayout::Cells);
        assert_eq!(c.coverage.speed_mps, Some(0.78));
        let key = "layout = \"cells\"\n";
        // A file from before the key existed keeps its meaning, spacings included.
        let c = with(|t| t.replace(key, "leg_spacing_m = 9.0\n")).unwrap();
        assert_eq!(
            (c.coverage.layout, c.coverage.leg_spacing_m),
            (CoverageLayout::Metres, Some(9.0))
        );
        let c = with(|t| {
            t.replace(
                key,
                "layout = \"metres\"\nwaypoint_spacing_m = 4.0\nleg_spacing_m = 9.0\n",
            )
        })
        .unwrap();
        assert_eq!(c.coverage.waypoint_spacing_m, Some(4.0));
        assert_eq!(
            Config::from_toml_str(&c.to_toml_string(), "round-trip").unwrap(),
            c
        );
        for (spacing, shown) in [
            (
                "waypoint_spacing_m = 4.0",
                "`coverage.waypoint_spacing_m` = 4",
            ),
            ("leg_spacing_m = 9.5", "`coverage.leg_spacing_m` = 9.5"),
        ] {
            let e = with(|t| t.replace(key, &format!("{key}{spacing}\n")))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(shown) && e.contains("layout = \"metres\""),
                "{e}"
            );
        }
        let e = with(|t| t.replace(key, "layout = \"spiral\"\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("spiral") && e.contains("layout"), "{e}");
    }

    #[test]
    fn fov_of_180_or_more_is_rejected() {
        let e = with(|t| t.replace("fov_y_deg = 60.0", "fov_y_deg = 180.0")).unwrap_err();
        assert!(e.to_string().contains("`sensor.fov_y_deg` = 180"), "{e}");
    }

    #[test]
    fn envelopes_out_of_order_are_rejected() {
        let e = with(|t| {
            t.replace(
                "above_altitude_m = 10.0\ndownsample = 2\n",
                "above_altitude_m = 10.0\ndownsample = 2\n\n[[sensor.envelopes]]\nabove_altitude_m = 5.0\ndownsample = 4\n",
            )
        })
        .unwrap_err();
        assert!(
            e.to_string()
                .contains("`sensor.envelopes[1].above_altitude_m` = 5"),
            "{e}"
        );
    }

    #[test]
    fn start_outside_bounds_is_rejected() {
        let e = with(|t| t.replace("start_x_m = 7.5", "start_x_m = 70.5")).unwrap_err();
        assert!(e.to_string().contains("`flight.start_x_m` = 70.5"), "{e}");
    }

    #[test]
    fn file_source_needs_a_path() {
        let e = with(|t| t.replace("source = \"random-field\"", "source = \"npy\"")).unwrap_err();
        assert!(e.to_string().contains("ground_truth.path"), "{e}");
    }

    #[test]
    fn wrong_type_is_reported_with_line() {
        let e = with(|t| t.replace("rows = 40", "rows = \"forty\"")).unwrap_err();
        let ConfigError::Parse { line, table, .. } = &e else {
            panic!("expected a parse error, got {e}")
        };
        assert!(*line > 1, "{e}");
        assert_eq!(table, "in [grid] ");
    }
}
