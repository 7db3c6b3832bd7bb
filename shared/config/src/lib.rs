//! Typed configuration of a terrain-ipp mission.
//!
//! Every key carries its unit in its name (`resolution_m`, `budget_s`). Files are TOML with unknown
//! keys rejected; each section (one module each) has its own `validate`, and
//! [`Config::validate`] runs them and adds the rules that tie sections together. Every error
//! names the key path and the offending value so a user can fix the file from the message alone.
//!
//! The built-in defaults are the `paper-sim` preset (`configs/paper-sim.toml`, embedded at build
//! time), so there is exactly one place where the paper's constants live.

mod bo;
pub mod calibration;
mod camera;
mod check;
mod cmaes;
mod coverage;
mod error;
mod executor;
mod flight;
pub mod footprint;
mod gp;
mod grid;
mod ground_truth;
mod ip;
mod mapping;
mod metrics;
mod pipeline;
mod planning;
mod rig_tree;
mod sensor;

use serde::{Deserialize, Serialize};
use std::path::Path;

pub use bo::{BoConfig, BoCost};
pub use camera::{CameraConfig, CameraSource, Distortion, IndexConfig, IndexKind, Intrinsics};
pub use cmaes::{CmaesConfig, CmaesResult};
pub use coverage::{CoverageConfig, CoverageLayout};
pub use error::ConfigError;
pub use executor::{CameraTrigger, ExecutorConfig, ExecutorKind, GeodeticOrigin, MavlinkConfig};
pub use flight::FlightConfig;
pub use gp::{GpConfig, KernelKind};
pub use grid::GridConfig;
pub use ground_truth::{GroundTruthConfig, GroundTruthSource};
pub use ip::IpConfig;
pub use mapping::{DENSE_MAX_CELLS, MAX_BAND_LENGTH_SCALES, MappingConfig, Representation};
pub use metrics::MetricsConfig;
pub use pipeline::{CrashPolicy, PROCESS_ROLES, PipelineConfig};
pub use planning::{ObjectiveForm, PlanningConfig, Precision};
pub use rig_tree::{RigTreeConfig, RigTreeExpansion};
pub use sensor::{EnvelopeConfig, NoiseModel, SensorConfig};

use error::parse_error;

/// The paper's simulation preset, compiled in as the built-in defaults.
pub const PAPER_SIM_TOML: &str = include_str!("../../../configs/paper-sim.toml");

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
    /// How the map is computed; all keys optional.
    #[serde(default)]
    pub mapping: MappingConfig,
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
    /// What flies the plans; absent: the simulated executor.
    #[serde(default)]
    pub executor: ExecutorConfig,
    /// The autopilot link of the MAVLink executor; all keys optional.
    #[serde(default)]
    pub mavlink: MavlinkConfig,
    /// The real camera of image ingest and `render`; absent: only the simulated camera, whose
    /// field of view `[sensor]` gives.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraConfig>,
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

    /// The paper preset on a `side` x `side` map of the same cells, centred, with the flight
    /// bounds at the map's edges (side 40 is the paper's map): what the benchmarks grow.
    pub fn paper_sim_square(side: usize) -> Self {
        let mut c = Self::paper_sim();
        let half = side as f64 * c.grid.resolution_m / 2.0;
        c.grid.rows = side;
        c.grid.cols = side;
        c.grid.origin_x_m = -half + c.grid.resolution_m;
        c.grid.origin_y_m = -half + c.grid.resolution_m;
        c.flight.x_min_m = -half;
        c.flight.x_max_m = half;
        c.flight.y_min_m = -half;
        c.flight.y_max_m = half;
        c
    }

    /// Reads, parses and validates a config file. Relative ground-truth paths resolve against the
    /// file's folder.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        let mut config = Self::from_toml_str_in(&text, &path.display().to_string(), path.parent())?;
        if let Some(p) = config.executor.images_dir.as_mut()
            && p.is_relative()
            && let Some(dir) = path.parent()
        {
            *p = dir.join(&*p);
        }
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
        Self::from_toml_str_in(text, origin, None)
    }

    /// As [`Config::from_toml_str`], with the folder a camera calibration file resolves
    /// against.
    pub fn from_toml_str_in(
        text: &str,
        origin: &str,
        base: Option<&Path>,
    ) -> Result<Self, ConfigError> {
        let mut config: Config = toml::from_str(text).map_err(|e| parse_error(&e, text, origin))?;
        // Which fields of view the text gives (the typed config cannot tell a left-out key).
        let table: toml::Table = toml::from_str(text).map_err(|e| parse_error(&e, text, origin))?;
        let sensor = table.get("sensor").and_then(|s| s.as_table());
        let given = |key: &str| sensor.is_some_and(|s| s.contains_key(key));
        let fov_given = [given("fov_x_deg"), given("fov_y_deg")];
        config.resolve_camera(base, fov_given)?;
        config.validate()?;
        Ok(config)
    }

    /// Reads the camera's calibration file and gives `[sensor]` the camera's field of view:
    /// filled in where `[sensor]` leaves it out, refused where it disagrees.
    fn resolve_camera(
        &mut self,
        base: Option<&Path>,
        fov_given: [bool; 2],
    ) -> Result<(), ConfigError> {
        let Some(camera) = self.camera.as_mut() else {
            for (key, given) in [
                ("sensor.fov_x_deg", fov_given[0]),
                ("sensor.fov_y_deg", fov_given[1]),
            ] {
                if !given {
                    return Err(ConfigError::invalid(
                        key,
                        "missing",
                        "give the field of view, or a [camera] it follows from",
                    ));
                }
            }
            return Ok(());
        };
        camera.resolve(base)?;
        camera.validate()?;
        let Some(intrinsics) = camera.intrinsics() else {
            return Ok(());
        };
        let (fov_x, fov_y) = intrinsics.fov_deg();
        for (key, value, given, derived) in [
            (
                "sensor.fov_x_deg",
                &mut self.sensor.fov_x_deg,
                fov_given[0],
                fov_x,
            ),
            (
                "sensor.fov_y_deg",
                &mut self.sensor.fov_y_deg,
                fov_given[1],
                fov_y,
            ),
        ] {
            if !given {
                *value = derived;
            } else if (*value - derived).abs() > 0.01 {
                return Err(ConfigError::invalid(
                    key,
                    *value,
                    format!(
                        "the camera's intrinsics give {derived:.4} degrees: leave the key out \
                         to take it from [camera], or make them agree"
                    ),
                ));
            }
        }
        Ok(())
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

    /// The map's representation against the grid and the prior it must hold.
    fn check_representation(&self) -> Result<(), ConfigError> {
        let n = self.cells();
        match self.mapping.representation {
            Representation::Dense if n > DENSE_MAX_CELLS => Err(ConfigError::invalid(
                "grid.rows",
                self.grid.rows,
                format!(
                    "with `grid.cols` = {} the map has {n} cells; the dense covariance holds at most {DENSE_MAX_CELLS} ({:.1} GB here): set mapping.representation = \"tiled\"",
                    self.grid.cols,
                    (n * n * 8) as f64 / 1e9
                ),
            )),
            Representation::Dense => Ok(()),
            Representation::Tiled => {
                if let Some(r) = self.gp.training_resolution_m {
                    return Err(ConfigError::invalid(
                        "gp.training_resolution_m",
                        r,
                        "the tiled map conditions its prior on the map's own cells; remove it or use mapping.representation = \"dense\"",
                    ));
                }
                let band = self.mapping.band(self.gp.length_scale_m);
                let shown = match self.mapping.band_m {
                    Some(b) => b.to_string(),
                    None => format!("{band} (the default, 7 x gp.length_scale_m)"),
                };
                if band < self.grid.resolution_m {
                    return Err(ConfigError::invalid(
                        "mapping.band_m",
                        shown,
                        format!("is narrower than one cell ({} m)", self.grid.resolution_m),
                    ));
                }
                if band > MAX_BAND_LENGTH_SCALES * self.gp.length_scale_m {
                    return Err(ConfigError::invalid(
                        "mapping.band_m",
                        shown,
                        format!(
                            "is wider than {MAX_BAND_LENGTH_SCALES} length scales ({} m), where every correlation is below 1e-13: it would only cost memory",
                            MAX_BAND_LENGTH_SCALES * self.gp.length_scale_m
                        ),
                    ));
                }
                Ok(())
            }
        }
    }

    /// Every section's own rules, then the rules that tie sections together.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.pipeline.validate()?;
        self.mavlink.validate()?;
        self.grid.validate()?;
        self.gp.validate()?;
        if let Some(r) = self.gp.training_resolution_m {
            let extent = self.grid.resolution_m * self.grid.rows.max(self.grid.cols) as f64;
            if r > extent {
                return Err(ConfigError::invalid(
                    "gp.training_resolution_m",
                    r,
                    format!("coarser than the whole map ({extent} m)"),
                ));
            }
        }
        self.sensor.validate()?;
        if let Some(c) = &self.camera {
            c.validate()?;
        }
        let images_in = self.camera.as_ref().map(|c| c.source) == Some(CameraSource::Images);
        if self.executor.kind == ExecutorKind::Images {
            if self.executor.images_dir.is_none() {
                return Err(ConfigError::invalid(
                    "executor.images_dir",
                    "missing",
                    "the images executor plays a folder of images with a poses.csv",
                ));
            }
            if !images_in {
                return Err(ConfigError::invalid(
                    "camera.source",
                    format!("{:?}", self.camera.as_ref().map(|c| c.source)),
                    "the images executor needs a [camera] with source = \"images\"",
                ));
            }
        }
        self.ground_truth.validate()?;
        self.flight.validate()?;
        self.metrics.validate()?;
        self.mapping.validate()?;
        self.check_representation()?;
        self.planning.validate()?;
        let f = &self.flight;
        for (i, &h) in self.planning.lattice_altitudes_m.iter().enumerate() {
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
        self.cmaes.validate()?;
        f.within_altitudes("coverage.altitude_m", self.coverage.altitude_m)?;
        self.coverage.validate()?;
        self.ip.validate()?;
        self.bo.validate()?;
        self.rig_tree.validate()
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

    const FIELD_1HA: &str = include_str!("../../../configs/field-1ha.toml");

    #[test]
    fn the_map_representation_must_suit_the_field() {
        let field = |edit: &dyn Fn(&str) -> String| {
            Config::from_toml_str(&edit(FIELD_1HA), "field.toml").map(|_| ())
        };
        field(&|t| t.to_string()).unwrap();
        let c = Config::from_toml_str(FIELD_1HA, "field.toml").unwrap();
        assert_eq!(
            (c.cells(), c.mapping.representation, c.mapping.tile()),
            (17_689, Representation::Tiled, 6)
        );
        assert!((c.mapping.band(c.gp.length_scale_m) - 7.0 * c.gp.length_scale_m).abs() < 1e-9);
        let dense = |t: &str| {
            t.replace(
                "representation = \"tiled\"\ntile_cells = 6\nband_m = 19.26380750500103\n",
                "",
            )
        };
        assert_eq!(
            field(&dense).unwrap_err().to_string(),
            "config key `grid.rows` = 133: with `grid.cols` = 133 the map has 17689 cells; the \
             dense covariance holds at most 16384 (2.5 GB here): set mapping.representation = \
             \"tiled\""
        );
        let e = field(&|t| t.replace("tile_cells = 6", "tile_cells = 1")).unwrap_err();
        assert_eq!(
            e.to_string(),
            "config key `mapping.tile_cells` = 1: must be 2 to 32 cells"
        );
        let e = field(&|t| t.replace("band_m = 19.26380750500103", "band_m = 0.5")).unwrap_err();
        assert_eq!(
            e.to_string(),
            "config key `mapping.band_m` = 0.5: is narrower than one cell (0.75 m)"
        );
        let e = field(&|t| t.replace("band_m = 19.26380750500103", "band_m = 60")).unwrap_err();
        assert_eq!(
            e.to_string(),
            "config key `mapping.band_m` = 60: is wider than 20 length scales (55.03945001428866 m), \
             where every correlation is below 1e-13: it would only cost memory"
        );
        let e = field(&|t| {
            t.replace("band_m = 19.26380750500103\n", "")
                .replace("resolution_m = 0.75", "resolution_m = 20.0")
        })
        .unwrap_err();
        assert!(
            e.to_string()
                .starts_with("config key `mapping.band_m` = 19.26")
                && e.to_string().contains(
                    " (the default, 7 x gp.length_scale_m): is narrower than one cell (20 m)"
                ),
            "{e}"
        );
        let e = field(&|t| t.replace("band_m = 19.26380750500103", "band_m = nan")).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("config key `mapping.band_m` = NaN"),
            "{e}"
        );
        let e = field(&|t| {
            t.replace(
                "prior_mean = 0.5",
                "prior_mean = 0.5\ntraining_resolution_m = 1.5",
            )
        })
        .unwrap_err();
        assert!(
            e.to_string()
                .starts_with("config key `gp.training_resolution_m` = 1.5: the tiled map"),
            "{e}"
        );
        // The paper preset stays dense, and refuses the tiled keys.
        let e = with(|t| t.replace("[mapping]\n", "[mapping]\nband_m = 10.0\n")).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("config key `mapping.band_m` = 10: only the tiled"),
            "{e}"
        );
        assert_eq!(
            Config::paper_sim().mapping.representation,
            Representation::Dense
        );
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
        let e = with(|t| t.replace("poll_ms = 20.0", "poll_ms = 0.0")).unwrap_err();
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

    /// One edit of the file each: a fov of 180, a start outside the bounds, a file source
    /// without a path; the error names the key (and the value where it has one).
    #[test]
    fn single_bad_values_are_rejected_by_key() {
        for (from, to, shown) in [
            (
                "fov_y_deg = 60.0",
                "fov_y_deg = 180.0",
                "`sensor.fov_y_deg` = 180",
            ),
            (
                "start_x_m = 7.5",
                "start_x_m = 70.5",
                "`flight.start_x_m` = 70.5",
            ),
            (
                "source = \"random-field\"",
                "source = \"npy\"",
                "ground_truth.path",
            ),
        ] {
            let e = with(|t| t.replace(from, to)).unwrap_err();
            assert!(e.to_string().contains(shown), "{e}");
        }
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
    fn wrong_type_is_reported_with_line() {
        let e = with(|t| t.replace("rows = 40", "rows = \"forty\"")).unwrap_err();
        let ConfigError::Parse { line, table, .. } = &e else {
            panic!("expected a parse error, got {e}")
        };
        assert!(*line > 1, "{e}");
        assert_eq!(table, "in [grid] ");
    }
}
