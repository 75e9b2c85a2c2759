//! The TOML configuration (one format for Rust and Python), parsed with serde.
//! Unknown keys and invalid values are rejected with the key and the reason.
//! The format is documented field by field in `docs/config.md`.

use alloc::collections::BTreeMap;
use alloc::string::{String, ToString};

use serde::Deserialize;

use crate::analysis::{Analysis, UnstableLoop};
use crate::kernel::Mode;
use crate::params::{
    AmplifierParams, FilterParams, KernelParams, LimitsParams, LoopParams, ParamError, PlantParams, Prefix, RigParams,
    SensorParams, SimulatorParams, SmcGains,
};
use crate::plant::ExternalForce;
use crate::reference::Reference;
use crate::scenario::Scenario;

/// The default configuration: the reference rig (a PSt150/5/60-class stack on a
/// 10 kHz loop) and the paper's five experiments.
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../../../configs/pst150.toml");

/// A configuration that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// Not valid TOML, an unknown key, a missing key or a value of the wrong type.
    #[error("{0}")]
    Parse(String),
    /// A value outside its valid range.
    #[error(transparent)]
    Invalid(#[from] ParamError),
    /// A scenario's value outside its valid range.
    #[error("scenario `{name}`: {error}")]
    Scenario {
        /// Scenario name.
        name: String,
        /// What is wrong.
        error: ParamError,
    },
    /// The gains make a sampled loop unstable.
    #[error(transparent)]
    Unstable(#[from] UnstableLoop),
    /// No scenario of that name.
    #[error("no scenario `{name}` in the configuration (have: {available})")]
    UnknownScenario {
        /// The name asked for.
        name: String,
        /// The names present, comma separated.
        available: String,
    },
}

/// One `[scenario.NAME]` table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioConfig {
    /// What the kernel controls.
    pub mode: Mode,
    /// Disturbance compensation on or off (default off).
    #[serde(default)]
    pub compensation: bool,
    /// Nominal feed-forward of the position controller (default on).
    #[serde(default = "yes")]
    pub feedforward: bool,
    /// Length in s.
    pub duration_s: f64,
    /// Metrics from this time on, in s (default 0).
    #[serde(default)]
    pub metric_from_s: f64,
    /// Noise seed (default 1).
    #[serde(default = "one")]
    pub seed: u64,
    /// The reference (V, m or N by mode).
    pub reference: Reference,
    /// The environment (default: none).
    #[serde(default)]
    pub external_force: ExternalForce,
    /// Free text.
    #[serde(default)]
    pub description: Option<String>,
    /// What the paper reports for this experiment (SI units).
    #[serde(default)]
    pub paper_value: Option<f64>,
    /// The paper's words, where it gives no number.
    #[serde(default)]
    pub paper_claim: Option<String>,
}

fn yes() -> bool {
    true
}

fn one() -> u64 {
    1
}

fn default_force_controller() -> SmcGains {
    crate::defaults::FORCE_CONTROLLER
}

fn default_filter() -> FilterParams {
    crate::defaults::FILTER
}

impl ScenarioConfig {
    /// The runnable scenario.
    pub fn scenario(&self) -> Scenario {
        Scenario {
            mode: self.mode,
            compensation: self.compensation,
            feedforward: self.feedforward,
            duration_s: self.duration_s,
            metric_from_s: self.metric_from_s,
            seed: self.seed,
            reference: self.reference,
            external_force: self.external_force,
        }
    }
}

/// A whole configuration file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The rig's true plant.
    pub plant: PlantParams,
    /// The amplifier.
    pub amplifier: AmplifierParams,
    /// The sensors.
    pub sensors: SensorParams,
    /// Loop timing.
    #[serde(rename = "loop")]
    pub loop_: LoopParams,
    /// Observer gains.
    pub observer: SmcGains,
    /// Position controller gains.
    pub controller: SmcGains,
    /// Force controller gains.
    #[serde(default = "default_force_controller")]
    pub force_controller: SmcGains,
    /// The nominal model.
    pub nominal: PlantParams,
    /// Filters.
    #[serde(default = "default_filter")]
    pub filter: FilterParams,
    /// Limits.
    #[serde(default)]
    pub limits: LimitsParams,
    /// Simulator settings.
    #[serde(default)]
    pub simulator: SimulatorParams,
    /// Scenarios by name.
    #[serde(default)]
    pub scenario: BTreeMap<String, ScenarioConfig>,
}

impl Config {
    /// Parses and validates a TOML document (including the loop analysis).
    ///
    /// # Errors
    /// The first problem found, naming the key and the reason.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The default configuration (the reference rig).
    ///
    /// # Errors
    /// Never for the shipped file; tested.
    pub fn default_config() -> Result<Self, ConfigError> {
        Self::from_toml_str(DEFAULT_CONFIG_TOML)
    }

    /// Validates every value, every scenario, and the stability of the loops.
    ///
    /// # Errors
    /// The first problem found.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.plant.validate(Prefix::Plant)?;
        self.rig_params().validate()?;
        self.kernel_params().validate()?;
        for (name, s) in &self.scenario {
            s.scenario().validate().map_err(|error| ConfigError::Scenario { name: name.clone(), error })?;
        }
        self.analysis().check()?;
        Ok(())
    }

    /// The loop analysis of this configuration.
    pub fn analysis(&self) -> Analysis {
        Analysis::new(&self.kernel_params(), &self.plant)
    }

    /// The simulated rig's parameters.
    pub fn rig_params(&self) -> RigParams {
        RigParams {
            sample_time_s: self.loop_.sample_time_s,
            delay_s: self.loop_.delay_s,
            plant: self.plant,
            amplifier: self.amplifier,
            sensors: self.sensors,
            simulator: self.simulator,
        }
    }

    /// The kernel's parameters.
    pub fn kernel_params(&self) -> KernelParams {
        KernelParams {
            sample_time_s: self.loop_.sample_time_s,
            delay_s: self.loop_.delay_s,
            nominal: self.nominal,
            amplifier: self.amplifier,
            sensors: self.sensors,
            observer: self.observer,
            controller: self.controller,
            force_controller: self.force_controller,
            filter: self.filter,
            limits: self.limits,
        }
    }

    /// The scenario called `name`.
    ///
    /// # Errors
    /// [`ConfigError::UnknownScenario`] listing the names present.
    pub fn scenario(&self, name: &str) -> Result<&ScenarioConfig, ConfigError> {
        self.scenario.get(name).ok_or_else(|| ConfigError::UnknownScenario {
            name: name.to_string(),
            available: self.scenario.keys().cloned().collect::<alloc::vec::Vec<_>>().join(", "),
        })
    }
}
