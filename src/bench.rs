//! The benchmark of the paper's Section VI (`terrain-ipp bench`): every method flies the same
//! ground truths (trial k = seed `seed_base + k`), and the results are aggregated as Table I
//! (time-averaged and final metrics, mean and 95% confidence interval over trials) and Fig. 5
//! (metric curves against mission time, mean and 95% band).
//!
//! Each (trial, method) is one [`crate::sim::run`] into `DIR/runs/<method>-<seed>`; a run
//! whose `summary.json` exists is not flown again, so an interrupted benchmark resumes where it
//! stopped. The aggregation reads everything back from the run directories, so a resumed
//! benchmark aggregates exactly as an uninterrupted one.

use crate::sim::MissionError;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;
use terrain_config::Config;
use terrain_mapping::metrics::MapMetrics;
use terrain_mission::{PlannerChoice, time_average, time_averaged_curve};
use terrain_record::figures::{FigureError, Legend, LinePlotSpec, Panel, Series, panels_png};
use terrain_record::formats as io;
use terrain_record::summary::{MissionSummary, SimExtra};
use terrain_sim::io::IoError;

/// The paper's Table I (time averages over 30 trials, the authors' simulator): Tr(P), RMSE,
/// WRMSE, MLL, WMLL.
pub const PAPER_TABLE_I: [(PlannerChoice, [f64; 5]); 6] = [
    (
        PlannerChoice::Lattice,
        [56.193, 0.0624, 0.0622, -0.880, -0.881],
    ),
    (
        PlannerChoice::Cmaes,
        [46.780, 0.0541, 0.0536, -0.976, -0.981],
    ),
    (PlannerChoice::Ip, [51.628, 0.0575, 0.0574, -0.918, -0.919]),
    (PlannerChoice::Bo, [62.121, 0.0646, 0.0642, -0.805, -0.808]),
    (
        PlannerChoice::RigTree,
        [68.581, 0.0696, 0.0696, -0.755, -0.757],
    ),
    (
        PlannerChoice::Coverage,
        [165.121, 0.0972, 0.0972, -0.685, -0.688],
    ),
];

/// Table I's columns: (key in summary.json, heading, decimals).
pub const COLUMNS: [(&str, &str, usize); 5] = [
    ("trace", "Tr(P)", 3),
    ("rmse", "RMSE", 4),
    ("wrmse", "WRMSE", 4),
    ("mll", "MLL", 3),
    ("wmll", "WMLL", 3),
];

/// Spacing of the time grid of the averages and curves (the paper's 0:0.1:B).
pub const TIME_STEP_S: f64 = 0.1;

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error("--trials must be at least 1")]
    NoTrials,
    #[error("--jobs must be at least 1")]
    NoJobs,
    #[error("no methods given; expected a list of {} or `all`", PlannerChoice::NAMES.join(", "))]
    NoMethods,
    #[error(
        "{0} holds a benchmark of another config (its config.toml differs); choose another --out or remove it"
    )]
    OtherConfig(PathBuf),
    #[error("{method} trial {trial} (seed {seed}): {source}")]
    Mission {
        method: &'static str,
        trial: usize,
        seed: u64,
        source: Box<MissionError>,
    },
    #[error("{path}: {reason}")]
    RunFile { path: PathBuf, reason: String },
    #[error(transparent)]
    Io(#[from] IoError),
    #[error("figure: {0}")]
    Figure(#[from] FigureError),
}

/// `lattice,cmaes,...` or `all` (every method, in Table I's order); repeated names count once.
pub fn parse_methods(list: &str) -> Result<Vec<PlannerChoice>, String> {
    if list.trim() == "all" {
        return Ok(PlannerChoice::TABLE_ORDER.to_vec());
    }
    let mut methods = Vec::new();
    for name in list.split(',').map(str::trim).filter(|n| !n.is_empty()) {
        let m: PlannerChoice = name.parse()?;
        if !methods.contains(&m) {
            methods.push(m);
        }
    }
    if methods.is_empty() {
        return Err(format!(
            "no methods in `{list}`; expected a comma-separated list of {} or `all`",
            PlannerChoice::NAMES.join(", ")
        ));
    }
    Ok(methods)
}

/// What to benchmark.
#[derive(Debug, Clone)]
pub struct BenchSpec {
    /// The resolved config every run flies (noise model and overrides applied).
    pub config: Config,
    pub trials: usize,
    pub methods: Vec<PlannerChoice>,
    /// Trial k flies seed `seed_base + k`.
    pub seed_base: u64,
    /// Missions flown at the same time (threads); each mission's CMA-ES then uses one thread
    /// when `jobs > 1` (results do not depend on it).
    pub jobs: usize,
    pub out: PathBuf,
    /// Names the config in table.md (e.g. its path).
    pub config_label: String,
}

impl BenchSpec {
    pub fn seed(&self, trial: usize) -> u64 {
        self.seed_base + trial as u64
    }

    /// The run directory of one (trial, method).
    pub fn run_dir(&self, method: PlannerChoice, trial: usize) -> PathBuf {
        self.out
            .join("runs")
            .join(format!("{}-{}", method.name(), self.seed(trial)))
    }
}

/// One (trial, method), read back from its run directory.
#[derive(Debug, Clone)]
pub struct TrialRun {
    pub trial: usize,
    pub seed: u64,
    pub method: PlannerChoice,
    pub final_metrics: MapMetrics,
    /// Zero-order hold on 0:0.1:budget, averaged over time.
    pub averaged: MapMetrics,
    /// Metrics after each fused frame.
    pub curve: Vec<(f64, MapMetrics)>,
    pub plans: usize,
    /// Objective evaluations of the optimiser (or tree), summed over the replans.
    pub evaluations: usize,
    /// Optimiser (or tree) wall time, summed over the replans.
    pub optimise_s: f64,
    /// Wall time of the whole simulated mission (NaN if not recorded).
    pub wall_s: f64,
}

/// Mean and 95% confidence half-width over trials.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stat {
    pub mean: f64,
    /// Student-t half-width t(0.975, n - 1) s / sqrt(n); NaN for fewer than 2 values.
    pub ci95: f64,
    pub n: usize,
}

/// Mean and 95% confidence half-width of the finite values.
pub fn mean_ci(values: &[f64]) -> Stat {
    let v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    let n = v.len();
    if n == 0 {
        return Stat {
            mean: f64::NAN,
            ci95: f64::NAN,
            n,
        };
    }
    let mean = v.iter().sum::<f64>() / n as f64;
    let ci95 = if n < 2 {
        f64::NAN
    } else {
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        t_975(n - 1) * (var / n as f64).sqrt()
    };
    Stat { mean, ci95, n }
}

/// The 0.975 quantile of Student's t with `df` degrees of freedom: tabulated to 30, then the
/// Cornish-Fisher expansion around the normal quantile (error < 1e-4 there).
pub fn t_975(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281, 2.2010,
        2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860, 2.0796, 2.0739,
        2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => TABLE[df - 1],
        _ => {
            let z: f64 = 1.959_963_984_540_054;
            let v = df as f64;
            z + (z.powi(3) + z) / (4.0 * v)
                + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * v * v)
                + (3.0 * z.powi(7) + 19.0 * z.powi(5) + 17.0 * z.powi(3) - 15.0 * z)
                    / (384.0 * v.powi(3))
        }
    }
}

/// One metric of [`MapMetrics`] by its summary.json key.
pub fn metric(m: &MapMetrics, key: &str) -> f64 {
    match key {
        "trace" => m.trace,
        "trace_interesting" => m.trace_interesting,
        "rmse" => m.rmse,
        "wrmse" => m.wrmse,
        "mll" => m.mll,
        "wmll" => m.wmll,
        _ => f64::NAN,
    }
}

/// A method's row of the table.
#[derive(Debug, Clone)]
pub struct MethodSummary {
    pub method: PlannerChoice,
    pub trials: usize,
    /// Per column of [`COLUMNS`]: the per-trial time averages over trials.
    pub averaged: [Stat; 5],
    pub final_metrics: [Stat; 5],
    pub plans: Stat,
    pub evaluations_per_replan: Stat,
    pub optimise_s_per_replan: Stat,
    pub wall_s: Stat,
}

/// Aggregates the trials of one method (the paper's way: each trial's curve held on
/// 0:0.1:budget and averaged over time, then the mean over trials).
pub fn summarise(method: PlannerChoice, runs: &[&TrialRun]) -> MethodSummary {
    let stat = |f: &dyn Fn(&TrialRun) -> f64| -> Stat {
        mean_ci(&runs.iter().map(|r| f(r)).collect::<Vec<_>>())
    };
    let per_replan = |total: f64, r: &TrialRun| {
        if r.plans == 0 {
            f64::NAN
        } else {
            total / r.plans as f64
        }
    };
    MethodSummary {
        method,
        trials: runs.len(),
        averaged: COLUMNS.map(|(key, _, _)| stat(&|r| metric(&r.averaged, key))),
        final_metrics: COLUMNS.map(|(key, _, _)| stat(&|r| metric(&r.final_metrics, key))),
        plans: stat(&|r| r.plans as f64),
        evaluations_per_replan: stat(&|r| per_replan(r.evaluations as f64, r)),
        optimise_s_per_replan: stat(&|r| per_replan(r.optimise_s, r)),
        wall_s: stat(&|r| r.wall_s),
    }
}

/// A metric curve held (zero-order) on 0, dt, ..., t_end per trial, then its mean and 95%
/// half-width over the trials that have a value at each tick; ticks without any are left out.
pub fn mean_curve(runs: &[&TrialRun], key: &str, t_end: f64, dt: f64) -> Vec<(f64, Stat)> {
    let ticks = (t_end / dt + 1e-9).floor() as usize;
    let mut cursor = vec![0usize; runs.len()];
    let mut out = Vec::with_capacity(ticks + 1);
    for i in 0..=ticks {
        let t = i as f64 * dt;
        let mut values = Vec::with_capacity(runs.len());
        for (r, k) in runs.iter().zip(cursor.iter_mut()) {
            while *k < r.curve.len() && r.curve[*k].0 <= t + 1e-9 {
                *k += 1;
            }
            if *k > 0 {
                values.push(metric(&r.curve[*k - 1].1, key));
            }
        }
        let s = mean_ci(&values);
        if s.mean.is_finite() {
            out.push((t, s));
        }
    }
    out
}

/// What a benchmark did.
#[derive(Debug, Clone)]
pub struct BenchReport {
    pub out: PathBuf,
    /// Missions flown by this invocation.
    pub ran: usize,
    /// Missions found finished in the output folder.
    pub skipped: usize,
    pub runs: Vec<TrialRun>,
    pub summaries: Vec<MethodSummary>,
    pub table_md: String,
    pub wall_s: f64,
}

/// Runs what is missing of the benchmark, then aggregates every run. `progress` gets one line
/// per finished mission (done/total, ETA) from the worker threads.
pub fn run_bench(
    spec: &BenchSpec,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<BenchReport, BenchError> {
    if spec.trials == 0 {
        return Err(BenchError::NoTrials);
    }
    if spec.jobs == 0 {
        return Err(BenchError::NoJobs);
    }
    if spec.methods.is_empty() {
        return Err(BenchError::NoMethods);
    }
    let t0 = Instant::now();
    let runs_dir = spec.out.join("runs");
    std::fs::create_dir_all(&runs_dir).map_err(|e| IoError::Io {
        path: runs_dir.clone(),
        reason: e.to_string(),
    })?;
    check_config(spec)?;
    remove_stale_staging(&runs_dir);

    let mut config = spec.config.clone();
    if spec.jobs > 1 {
        config.cmaes.threads = 1;
    }
    let all: Vec<(usize, PlannerChoice)> = (0..spec.trials)
        .flat_map(|t| spec.methods.iter().map(move |&m| (t, m)))
        .collect();
    let todo: Vec<(usize, PlannerChoice)> = all
        .iter()
        .copied()
        .filter(|&(t, m)| !spec.run_dir(m, t).join("summary.json").is_file())
        .collect();
    let skipped = all.len() - todo.len();
    progress(&format!(
        "bench: {} trials x {} methods = {} runs; {skipped} already done, {} to run on {} job(s)",
        spec.trials,
        spec.methods.len(),
        all.len(),
        todo.len(),
        spec.jobs.min(todo.len()).max(1)
    ));

    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let failure: Mutex<Option<BenchError>> = Mutex::new(None);
    let start = Instant::now();
    std::thread::scope(|scope| {
        for _ in 0..spec.jobs.min(todo.len()) {
            scope.spawn(|| {
                loop {
                    if stop.load(Ordering::SeqCst) {
                        return;
                    }
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(&(trial, method)) = todo.get(i) else {
                        return;
                    };
                    let seed = spec.seed(trial);
                    let t_run = Instant::now();
                    let result = crate::sim::run(
                        &config,
                        method,
                        seed,
                        &spec.run_dir(method, trial),
                        &mut |_| {},
                    );
                    if let Err(source) = result {
                        stop.store(true, Ordering::SeqCst);
                        let mut f = failure.lock().unwrap_or_else(|e| e.into_inner());
                        f.get_or_insert(BenchError::Mission {
                            method: method.name(),
                            trial,
                            seed,
                            source: Box::new(source),
                        });
                        return;
                    }
                    let n = done.fetch_add(1, Ordering::SeqCst) + 1;
                    let elapsed = start.elapsed().as_secs_f64();
                    let eta = elapsed / n as f64 * (todo.len() - n) as f64;
                    progress(&format!(
                        "bench: [{:>w$}/{}] {} trial {trial} (seed {seed}) in {:.1} s; elapsed {}, ETA {}",
                        skipped + n,
                        all.len(),
                        method.name(),
                        t_run.elapsed().as_secs_f64(),
                        clock(elapsed),
                        clock(eta),
                        w = all.len().to_string().len(),
                    ));
                }
            });
        }
    });
    if let Some(e) = failure.into_inner().unwrap_or_else(|e| e.into_inner()) {
        return Err(e);
    }

    let runs = all
        .iter()
        .map(|&(t, m)| read_run(spec, t, m))
        .collect::<Result<Vec<_>, _>>()?;
    let summaries: Vec<MethodSummary> = spec
        .methods
        .iter()
        .map(|&m| {
            let of: Vec<&TrialRun> = runs.iter().filter(|r| r.method == m).collect();
            summarise(m, &of)
        })
        .collect();
    let table_md = table_markdown(spec, &summaries);
    io::write_text(&spec.out.join("trials.csv"), &trials_csv(&runs))?;
    io::write_text(&spec.out.join("table.md"), &table_md)?;
    io::write_text(&spec.out.join("table.csv"), &table_csv(&summaries))?;
    curves_figure(spec, &runs)?;
    map_evolution_figure(spec)?;
    Ok(BenchReport {
        out: spec.out.clone(),
        ran: todo.len(),
        skipped,
        runs,
        summaries,
        table_md,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// `h:mm:ss` or `m:ss`.
fn clock(s: f64) -> String {
    if !s.is_finite() {
        return "?".into();
    }
    let s = s.round() as u64;
    if s >= 3600 {
        format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
    } else {
        format!("{}:{:02}", s / 60, s % 60)
    }
}

/// The config a benchmark folder was started with must be the one it is resumed with (the
/// CMA-ES thread count aside: results do not depend on it). Writes `config.toml` the first time.
fn check_config(spec: &BenchSpec) -> Result<(), BenchError> {
    let fingerprint = |c: &Config| {
        let mut c = c.clone();
        c.cmaes.threads = 0;
        c.to_toml_string()
    };
    let path = spec.out.join("config.toml");
    let ours = fingerprint(&spec.config);
    if path.is_file() {
        let text = std::fs::read_to_string(&path).map_err(|e| IoError::Io {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        let theirs = Config::from_toml_str(&text, &path.display().to_string())
            .map(|c| fingerprint(&c))
            .map_err(|e| BenchError::RunFile {
                path: path.clone(),
                reason: e.to_string(),
            })?;
        if theirs != ours {
            return Err(BenchError::OtherConfig(spec.out.clone()));
        }
        return Ok(());
    }
    io::write_text(&path, &spec.config.to_toml_string())?;
    Ok(())
}

/// Removes the staging folders (`.NAME.partial-PID`) of runs whose process is gone, e.g. after
/// Ctrl-C.
fn remove_stale_staging(runs_dir: &Path) {
    let Ok(entries) = std::fs::read_dir(runs_dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix('.')
            .and_then(|n| n.rsplit_once(".partial-"))
            .and_then(|(_, pid)| pid.parse::<u32>().ok())
        else {
            continue;
        };
        let alive = pid == std::process::id() || Path::new("/proc").join(pid.to_string()).exists();
        if !alive {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

fn run_file_error(path: &Path, reason: impl Into<String>) -> BenchError {
    BenchError::RunFile {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Reads a metrics.csv (`t_s,trace,trace_interesting,rmse,wrmse,mll,wmll`).
pub fn read_metrics_csv(path: &Path) -> Result<Vec<(f64, MapMetrics)>, BenchError> {
    let text = std::fs::read_to_string(path).map_err(|e| run_file_error(path, e.to_string()))?;
    terrain_record::rundir::read_metrics_csv(&text).map_err(|e| run_file_error(path, e.to_string()))
}

fn read_run(spec: &BenchSpec, trial: usize, method: PlannerChoice) -> Result<TrialRun, BenchError> {
    let dir = spec.run_dir(method, trial);
    let path = dir.join("summary.json");
    let text = std::fs::read_to_string(&path).map_err(|e| run_file_error(&path, e.to_string()))?;
    let s: MissionSummary<SimExtra> =
        serde_json::from_str(&text).map_err(|e| run_file_error(&path, e.to_string()))?;
    let replans = &s.timings.replans;
    let curve = read_metrics_csv(&dir.join("metrics.csv"))?;
    Ok(TrialRun {
        trial,
        seed: spec.seed(trial),
        method,
        final_metrics: s.final_metrics,
        averaged: time_averaged_curve(&curve, spec.config.flight.budget_s),
        curve,
        plans: replans.len(),
        evaluations: replans.iter().map(|r| r.evaluations).sum(),
        optimise_s: replans.iter().map(|r| r.optimise_s).sum(),
        wall_s: s.extra.mission_wall_s,
    })
}

/// `trials.csv`: one row per trial and method.
pub fn trials_csv(runs: &[TrialRun]) -> String {
    let mut s = String::from("trial,seed,method");
    for prefix in ["final", "time_averaged"] {
        for (key, _, _) in COLUMNS {
            let _ = write!(s, ",{prefix}_{key}");
        }
    }
    s.push_str(
        ",plans,evaluations,evaluations_per_replan,optimise_s,optimise_s_per_replan,wall_s\n",
    );
    for r in runs {
        let _ = write!(s, "{},{},{}", r.trial, r.seed, r.method.name());
        for m in [&r.final_metrics, &r.averaged] {
            for (key, _, _) in COLUMNS {
                let _ = write!(s, ",{}", metric(m, key));
            }
        }
        let per = |x: f64| {
            if r.plans == 0 {
                f64::NAN
            } else {
                x / r.plans as f64
            }
        };
        let _ = writeln!(
            s,
            ",{},{},{},{},{},{}",
            r.plans,
            r.evaluations,
            per(r.evaluations as f64),
            r.optimise_s,
            per(r.optimise_s),
            r.wall_s
        );
    }
    s
}

/// The paper's Table I row of a method.
pub fn paper_row(method: PlannerChoice) -> Option<[f64; 5]> {
    PAPER_TABLE_I
        .iter()
        .find(|(m, _)| *m == method)
        .map(|(_, v)| *v)
}

fn fmt_stat(s: &Stat, decimals: usize) -> String {
    if !s.mean.is_finite() {
        "n/a".into()
    } else if s.ci95.is_finite() {
        format!("{:.d$} ± {:.d$}", s.mean, s.ci95, d = decimals)
    } else {
        format!("{:.d$}", s.mean, d = decimals)
    }
}

/// `table.md`: Table I's columns, ours (time-averaged and final, mean ± 95% CI) beside the
/// paper's, then the optimisation effort per method.
pub fn table_markdown(spec: &BenchSpec, summaries: &[MethodSummary]) -> String {
    let c = &spec.config;
    let noise = match c.sensor.noise_model {
        terrain_config::NoiseModel::Correct => "correct",
        terrain_config::NoiseModel::AuthorsBug => "authors-bug",
    };
    let mut s = format!(
        "# Benchmark: {} trial(s) on {}, camera noise `{noise}`, seeds {}..={}\n\n",
        spec.trials,
        spec.config_label,
        spec.seed(0),
        spec.seed(spec.trials - 1)
    );
    let _ = writeln!(
        s,
        "Mean ± 95% confidence half-width (Student t) over trials. *Time-averaged*: each trial's \
         curve held (zero-order) on 0:{TIME_STEP_S}:{} s and averaged over time, as the paper's \
         Table I; *final*: at the end of the budget. *Paper*: Table I (30 trials, the authors' \
         simulator, whose camera noise is the `authors-bug` model).\n",
        c.flight.budget_s
    );
    s.push_str("| method | | Tr(P) | RMSE | WRMSE | MLL | WMLL |\n|---|---|---|---|---|---|---|\n");
    for m in summaries {
        let row = |stats: &[Stat; 5]| {
            COLUMNS
                .iter()
                .zip(stats)
                .map(|((_, _, d), st)| fmt_stat(st, *d))
                .collect::<Vec<_>>()
                .join(" | ")
        };
        let _ = writeln!(
            s,
            "| {} | time-averaged | {} |",
            m.method.label(),
            row(&m.averaged)
        );
        let _ = writeln!(s, "| | final | {} |", row(&m.final_metrics));
        if let Some(p) = paper_row(m.method) {
            let cells: Vec<String> = COLUMNS
                .iter()
                .zip(p)
                .map(|((_, _, d), v)| format!("{v:.d$}", d = d))
                .collect();
            let _ = writeln!(s, "| | paper Table I | {} |", cells.join(" | "));
        }
    }
    s.push_str(
        "\nOptimisation effort per replan (mean ± 95% CI over trials; evaluations of the \
         optimiser or tree, the lattice's single-capture scores not counted; wall times on this \
         machine):\n\n",
    );
    s.push_str(
        "| method | trials | replans | evaluations / replan | optimiser s / replan | mission wall s |\n|---|---|---|---|---|---|\n",
    );
    for m in summaries {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} |",
            m.method.label(),
            m.trials,
            fmt_stat(&m.plans, 1),
            fmt_stat(&m.evaluations_per_replan, 0),
            fmt_stat(&m.optimise_s_per_replan, 3),
            fmt_stat(&m.wall_s, 1),
        );
    }
    s
}

/// `table.csv`: per method and statistic (`time_averaged`, `final`, `paper`), each column's
/// mean and 95% half-width (empty for the paper's numbers), and the number of trials.
pub fn table_csv(summaries: &[MethodSummary]) -> String {
    let mut s = String::from("method,statistic,trials");
    for (key, _, _) in COLUMNS {
        let _ = write!(s, ",{key},{key}_ci95");
    }
    s.push('\n');
    for m in summaries {
        for (label, stats) in [("time_averaged", &m.averaged), ("final", &m.final_metrics)] {
            let _ = write!(s, "{},{label},{}", m.method.name(), m.trials);
            for st in stats {
                let _ = write!(s, ",{},{}", st.mean, st.ci95);
            }
            s.push('\n');
        }
        if let Some(p) = paper_row(m.method) {
            let _ = write!(s, "{},paper,30", m.method.name());
            for v in p {
                let _ = write!(s, ",{v},");
            }
            s.push('\n');
        }
    }
    s
}

/// Colour of a method in the figures: the same for the same method in every figure.
fn colour(method: PlannerChoice) -> usize {
    PlannerChoice::TABLE_ORDER
        .iter()
        .position(|m| *m == method)
        .unwrap_or(0)
}

/// `metrics.png`: as the paper's Fig. 5, every method's mean curve with its 95% band against
/// mission time, Tr(P) on a log scale; one panel per metric.
fn curves_figure(spec: &BenchSpec, runs: &[TrialRun]) -> Result<(), FigureError> {
    let budget = spec.config.flight.budget_s;
    let panels_def: [(&str, &str, bool); 6] = [
        ("trace", "Tr(P) (log scale)", true),
        (
            "trace_interesting",
            "Tr(P) of cells with mean >= mu_th (log)",
            true,
        ),
        ("rmse", "RMSE", false),
        ("wrmse", "WRMSE", false),
        ("mll", "MLL", false),
        ("wmll", "WMLL", false),
    ];
    let mut specs = Vec::new();
    let mut series = Vec::new();
    for (i, (key, title, log_y)) in panels_def.iter().enumerate() {
        let mut s = Vec::new();
        for &m in &spec.methods {
            let of: Vec<&TrialRun> = runs.iter().filter(|r| r.method == m).collect();
            let curve = mean_curve(&of, key, budget, TIME_STEP_S);
            // On a log axis a band reaching below zero is drawn down to a tenth of the mean.
            let floor = |mean: f64| {
                if *log_y {
                    mean / 10.0
                } else {
                    f64::NEG_INFINITY
                }
            };
            let keep = |mean: f64| !*log_y || mean > 0.0;
            let mean: Vec<(f64, f64)> = curve
                .iter()
                .filter(|(_, st)| keep(st.mean))
                .map(|(t, st)| (*t, st.mean))
                .collect();
            let band: Vec<(f64, f64, f64)> = curve
                .iter()
                .filter(|(_, st)| keep(st.mean) && st.ci95.is_finite())
                .map(|(t, st)| {
                    (
                        *t,
                        (st.mean - st.ci95).max(floor(st.mean)),
                        st.mean + st.ci95,
                    )
                })
                .collect();
            s.push(Series::new(m.label(), colour(m), mean).with_band(band));
        }
        specs.push(LinePlotSpec {
            title: format!("{title}, mean and 95% band over {} trial(s)", spec.trials),
            y_label: (*title).to_string(),
            log_y: *log_y,
            x_range: Some((0.0, budget)),
            legend: if i == 0 {
                Legend::UpperRight
            } else {
                Legend::Hidden
            },
            ..LinePlotSpec::default()
        });
        series.push(s);
    }
    let panels: Vec<Panel<'_>> = specs
        .iter()
        .zip(&series)
        .map(|(spec, series)| Panel::Line { spec, series })
        .collect();
    panels_png(&spec.out.join("metrics.png"), 3, (720, 460), &panels)
}

/// `map_evolution.png`: the first trial's map evolution (as the paper's Fig. 6) of CMA-ES, or of
/// the first method when CMA-ES is not benchmarked, copied from its run directory.
fn map_evolution_figure(spec: &BenchSpec) -> Result<(), BenchError> {
    let method = if spec.methods.contains(&PlannerChoice::Cmaes) {
        PlannerChoice::Cmaes
    } else {
        spec.methods[0]
    };
    let from = spec.run_dir(method, 0).join("map_evolution.png");
    let to = spec.out.join("map_evolution.png");
    std::fs::copy(&from, &to).map_err(|e| IoError::Io {
        path: from.clone(),
        reason: e.to_string(),
    })?;
    Ok(())
}

/// The time average of one trial's metric, as in the table (exposed for tests and scripts).
pub fn trial_time_average(curve: &[(f64, MapMetrics)], key: &str, budget_s: f64) -> f64 {
    let s: Vec<(f64, f64)> = curve.iter().map(|(t, m)| (*t, metric(m, key))).collect();
    time_average(&s, budget_s, TIME_STEP_S)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(v: f64) -> MapMetrics {
        MapMetrics {
            trace: v,
            trace_interesting: v / 2.0,
            rmse: v / 10.0,
            wrmse: v / 10.0,
            mll: -v,
            wmll: -v,
        }
    }

    fn run(trial: usize, curve: Vec<(f64, MapMetrics)>) -> TrialRun {
        let averaged = time_averaged_curve(&curve, 0.5);
        TrialRun {
            trial,
            seed: trial as u64 + 1,
            method: PlannerChoice::Cmaes,
            final_metrics: curve.last().unwrap().1,
            averaged,
            curve,
            plans: 2,
            evaluations: 10,
            optimise_s: 1.0,
            wall_s: 3.0,
        }
    }

    #[test]
    fn aggregation_reproduces_a_hand_computed_time_average_and_interval() {
        // Trial 0: 4 at t = 0, 2 from t = 0.25; on 0:0.1:0.5 the ticks hold 4, 4, 4, 2, 2, 2: 3.
        // Trial 1: 6 at t = 0, 1 from t = 0.1: 6, 1, 1, 1, 1, 1 -> 11 / 6.
        let a = run(0, vec![(0.0, m(4.0)), (0.25, m(2.0))]);
        let b = run(1, vec![(0.0, m(6.0)), (0.1, m(1.0))]);
        assert!((a.averaged.trace - 3.0).abs() < 1e-12);
        assert!((b.averaged.trace - 11.0 / 6.0).abs() < 1e-12);
        assert!((trial_time_average(&a.curve, "mll", 0.5) + 3.0).abs() < 1e-12);
        let s = summarise(PlannerChoice::Cmaes, &[&a, &b]);
        assert_eq!(s.trials, 2);
        // Mean of 3 and 11/6 = 29/12; sample sd = |3 - 11/6| / sqrt(2) = 7/6/sqrt(2);
        // half-width = t(0.975, 1) * sd / sqrt(2) = 12.7062 * 7/12.
        let tr = s.averaged[0];
        assert!((tr.mean - 29.0 / 12.0).abs() < 1e-12, "{tr:?}");
        assert!((tr.ci95 - 12.7062 * 7.0 / 12.0).abs() < 1e-9, "{tr:?}");
        assert_eq!(tr.n, 2);
        // RMSE column is a tenth of the trace.
        assert!((s.averaged[1].mean - 29.0 / 120.0).abs() < 1e-12);
        // Final: 2 and 1.
        assert!((s.final_metrics[0].mean - 1.5).abs() < 1e-12);
        assert!((s.evaluations_per_replan.mean - 5.0).abs() < 1e-12);
        assert!((s.optimise_s_per_replan.mean - 0.5).abs() < 1e-12);

        // The curve band: at t = 0.2 the trials hold 4 and 1.
        let curve = mean_curve(&[&a, &b], "trace", 0.5, 0.1);
        assert_eq!(curve.len(), 6);
        assert!((curve[2].0 - 0.2).abs() < 1e-12);
        assert!((curve[2].1.mean - 2.5).abs() < 1e-12);
        let half = 12.7062 * (4.5f64).sqrt() / 2f64.sqrt();
        assert!((curve[2].1.ci95 - half).abs() < 1e-9, "{:?}", curve[2]);
    }

    #[test]
    fn confidence_interval_edge_cases_and_t_quantiles() {
        let one = mean_ci(&[2.0]);
        assert_eq!(one.mean, 2.0);
        assert!(one.ci95.is_nan());
        assert!(mean_ci(&[]).mean.is_nan());
        // NaNs are left out.
        assert_eq!(mean_ci(&[1.0, f64::NAN, 3.0]).n, 2);
        assert!((t_975(30) - 2.0423).abs() < 1e-4);
        // Beyond the table the expansion continues smoothly towards 1.96.
        assert!((t_975(31) - 2.0395).abs() < 2e-4);
        assert!((t_975(1000) - 1.9623).abs() < 2e-4);
        assert!(t_975(0).is_nan());
    }

    #[test]
    fn method_lists_parse() {
        assert_eq!(parse_methods("all").unwrap().len(), 6);
        assert_eq!(
            parse_methods("cmaes, lattice,cmaes").unwrap(),
            vec![PlannerChoice::Cmaes, PlannerChoice::Lattice]
        );
        let e = parse_methods("lattice,rrt").unwrap_err();
        assert!(e.contains("unknown planner `rrt`"), "{e}");
        assert!(parse_methods(" , ").is_err());
    }

    #[test]
    fn tables_carry_the_paper_numbers() {
        let a = run(0, vec![(0.0, m(4.0)), (0.25, m(2.0))]);
        let b = run(1, vec![(0.0, m(6.0)), (0.1, m(1.0))]);
        let s = summarise(PlannerChoice::Cmaes, &[&a, &b]);
        let spec = BenchSpec {
            config: Config::paper_sim(),
            trials: 2,
            methods: vec![PlannerChoice::Cmaes],
            seed_base: 1,
            jobs: 1,
            out: PathBuf::from("unused"),
            config_label: "paper-sim".into(),
        };
        let md = table_markdown(&spec, std::slice::from_ref(&s));
        assert!(md.contains("| CMA-ES | time-averaged | 2.417 ± "), "{md}");
        assert!(
            md.contains("| | paper Table I | 46.780 | 0.0541 | 0.0536 | -0.976 | -0.981 |"),
            "{md}"
        );
        let csv = table_csv(&[s]);
        assert_eq!(csv.lines().count(), 4);
        assert!(csv.contains("cmaes,paper,30,46.78,,0.0541,"), "{csv}");
        let rows = trials_csv(&[a, b]);
        assert_eq!(rows.lines().count(), 3);
        assert!(rows.starts_with("trial,seed,method,final_trace,"));
    }
}
