//! The TOML configuration (one format for Rust and Python), parsed with serde.
//! Unknown keys and invalid values are rejected with the key and the reason.
//! The format is documented field by field in `docs/config.md`.

use alloc::collections::BTreeMap;
use alloc::string::{String, ToString};

use serde::{Deserialize, Serialize};

use crate::analysis::{learning_convergence, Analysis, UnstableLoop};
use crate::kernel::Mode;
use crate::learning::LearningParams;
use crate::params::{
    AmplifierParams, FilterParams, KernelParams, LimitsParams, LoopParams, ObserverModelParams, ParamError,
    PlantParams, Prefix, RigParams, SensorParams, SimulatorParams, SmcGains,
};
use crate::pid::PidParams;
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
    /// A scenario's value outside its valid range; shown with the key in the
    /// file (`scenario.NAME.reference.rise_s`).
    #[error("invalid parameter `scenario.{name}.{key}`: {reason} (got {value})", key = error.field.strip_prefix("scenario.").unwrap_or(error.field), reason = error.reason, value = crate::params::Shown(error.value))]
    Scenario {
        /// Scenario name.
        name: String,
        /// What is wrong.
        error: ParamError,
    },
    /// The gains make a sampled loop unstable.
    #[error(transparent)]
    Unstable(#[from] UnstableLoop),
    /// The learned feed-forward's gains would not converge in a scenario.
    #[error(
        "scenario `{name}`: the learning (`learning.gain`, `learning.lead_periods`, `learning.q_cutoff_hz`) would not converge on the {plant} plant: sup |Q (1 - L e^(jw lead) G)| = {factor:.4} at {frequency_hz:.0} Hz (must be < 1); lower learning.gain or learning.q_cutoff_hz, or change learning.lead_periods (docs/gains.md)"
    )]
    Learning {
        /// Scenario name.
        name: String,
        /// `rig` or `small-signal`.
        plant: &'static str,
        /// The convergence factor.
        factor: f64,
        /// Where it peaks, in Hz.
        frequency_hz: f64,
    },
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
    /// Reference periods the learned feed-forward learns before the metric's
    /// last period (default 0: no learning).
    #[serde(default)]
    pub learning_cycles: u32,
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

/// `[force_controller]` with the documented default for each key it omits.
fn force_controller_keys<'de, D: serde::Deserializer<'de>>(d: D) -> Result<SmcGains, D::Error> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Keys {
        c: Option<f64>,
        d: Option<f64>,
        k_u: Option<f64>,
    }
    let keys = Keys::deserialize(d)?;
    let mut g = default_force_controller();
    if let Some(c) = keys.c {
        g.c = c;
    }
    if let Some(d) = keys.d {
        g.d = d;
    }
    if let Some(k_u) = keys.k_u {
        g.k_u = k_u;
    }
    Ok(g)
}

/// A parse error as `` `key.path`: reason (line L, column C) ``: the dotted key
/// of the value or table that failed, the reason in the words of the format
/// (no Rust type names), where in the text.
fn parse_error(text: &str, path: &str, error: &toml::de::Error) -> ConfigError {
    let message = plain_words(error.message().trim());
    let at = error.span().map(|span| {
        let before = text.get(..span.start).unwrap_or(text);
        let line = before.matches('\n').count() + 1;
        let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
        alloc::format!(" (line {line}, column {column})")
    });
    let at = at.unwrap_or_default();
    // `missing field `x`` at table `t` is key `t.x`.
    if let Some(rest) = message.strip_prefix("missing field `") {
        if let Some(name) = rest.strip_suffix('`') {
            let key = if path.is_empty() || path == "." { name.to_string() } else { alloc::format!("{path}.{name}") };
            return ConfigError::Parse(alloc::format!("`{key}`: required key is missing{at}"));
        }
    }
    // A type error inside a tagged table (a reference, an external force) is
    // reported by serde at the table: find the value it means.
    let inner = inner_key(text, path, &message);
    let path = match &inner {
        Some(sub) => alloc::format!("{path}{sub}"),
        None => path.to_string(),
    };
    if path.is_empty() || path == "." {
        ConfigError::Parse(alloc::format!("{message}{at}"))
    } else {
        ConfigError::Parse(alloc::format!("`{path}`: {message}{at}"))
    }
}

/// The keys whose values are arrays: the two-element sensor ranges and a
/// reference's list of segments. Everything else is a value or a table.
const ARRAY_KEYS: [&str; 3] = ["range_m", "range_n", "segments"];

/// Refuses an array where the format has a table (`notch_1 = [1.0, 2.0]` for
/// `[pid.notch_1]`, a segment written `["constant", 1.0, 0.1]`): serde reads a
/// sequence into a struct or a tagged enum positionally, so without this such a
/// file would load with its fields assigned by order. Runs after serde accepted
/// the document (a value of the wrong type is serde's error, with its wording).
fn refuse_positional_tables(table: &toml::Table, path: &str) -> Result<(), ConfigError> {
    for (key, value) in table {
        let at = if path.is_empty() { key.clone() } else { alloc::format!("{path}.{key}") };
        match value {
            toml::Value::Table(t) => refuse_positional_tables(t, &at)?,
            toml::Value::Array(items) if key == "segments" => {
                for (i, item) in items.iter().enumerate() {
                    match item {
                        toml::Value::Table(t) => refuse_positional_tables(t, &alloc::format!("{at}[{i}]"))?,
                        _ => {
                            return Err(ConfigError::Parse(alloc::format!(
                                "`{at}[{i}]`: a segment is a table with a `kind` ({{ kind = \"constant\", ... }}), not a list of values"
                            )))
                        }
                    }
                }
            }
            toml::Value::Array(_) if ARRAY_KEYS.contains(&key.as_str()) => {}
            toml::Value::Array(_) => {
                return Err(ConfigError::Parse(alloc::format!(
                    "`{at}`: this is a table (`[{at}]` with its keys), not an array; only {} hold arrays",
                    "`range_m`, `range_n` and `segments`"
                )))
            }
            _ => {}
        }
    }
    Ok(())
}

/// The key inside the table at `path` whose value has the wrong type, for a
/// type error (`invalid type: string "x", expected a number`) that serde
/// reports at the table itself (the fields of an internally tagged enum, such
/// as a reference's), as `.field` or `.segments[3].field`; None when the table
/// holds no such value or several (the message then stays at the table).
fn inner_key(text: &str, path: &str, message: &str) -> Option<String> {
    let found = message.strip_prefix("invalid type: ")?;
    let found = &found[..found.find(", expected")?];
    let mut node = toml::Value::Table(text.parse::<toml::Table>().ok()?);
    for part in path.split('.').filter(|p| !p.is_empty()) {
        let (name, index) = match part.split_once('[') {
            Some((n, rest)) => (n, Some(rest.strip_suffix(']')?.parse::<usize>().ok()?)),
            None => (part, None),
        };
        node = node.get(name)?.clone();
        if let Some(i) = index {
            node = node.get(i)?.clone();
        }
    }
    if !matches!(node, toml::Value::Table(_) | toml::Value::Array(_)) {
        return None;
    }
    fn walk(v: &toml::Value, at: String, found: &str, hits: &mut alloc::vec::Vec<String>) {
        match v {
            toml::Value::Table(t) if !at.is_empty() && !t.contains_key("kind") && found == "map" => hits.push(at),
            toml::Value::Table(t) => {
                for (k, e) in t {
                    if !(k == "kind" && e.is_str()) {
                        walk(e, alloc::format!("{at}.{k}"), found, hits);
                    }
                }
            }
            toml::Value::Array(a) if !a.is_empty() && a.iter().all(toml::Value::is_table) => {
                for (i, e) in a.iter().enumerate() {
                    walk(e, alloc::format!("{at}[{i}]"), found, hits);
                }
            }
            leaf => {
                let hit = match leaf {
                    toml::Value::String(s) => found == alloc::format!("string {s:?}"),
                    toml::Value::Array(_) => found == "sequence",
                    toml::Value::Boolean(b) => found == alloc::format!("boolean `{b}`"),
                    toml::Value::Datetime(_) => found.starts_with("datetime") || found == "map",
                    toml::Value::Integer(_) => found.starts_with("integer"),
                    toml::Value::Float(_) => found.starts_with("floating point"),
                    toml::Value::Table(_) => false,
                };
                if hit {
                    hits.push(at);
                }
            }
        }
    }
    let mut hits = alloc::vec::Vec::new();
    walk(&node, String::new(), found, &mut hits);
    (hits.len() == 1).then(|| hits.swap_remove(0))
}

/// serde's messages name Rust types (`expected u8`); these are the words of
/// the configuration format instead.
fn plain_words(message: &str) -> String {
    const TYPES: [(&str, &str); 10] = [
        ("expected u8", "expected an integer from 0 to 255"),
        ("expected u16", "expected an integer from 0 to 65535"),
        ("expected u32", "expected an integer from 0 to 4294967295"),
        ("expected u64", "expected an integer from 0 to 18446744073709551615"),
        ("expected usize", "expected an integer >= 0"),
        ("expected i64", "expected an integer"),
        ("expected i32", "expected an integer"),
        ("expected f64", "expected a number"),
        ("expected f32", "expected a number"),
        ("expected a borrowed string", "expected a string"),
    ];
    let mut out = message.to_string();
    for (rust, words) in TYPES {
        if let Some(i) = out.find(rust) {
            let end = i + rust.len();
            // whole words only: `expected u8` but not `expected u80`
            if !out[end..].starts_with(|c: char| c.is_ascii_alphanumeric()) {
                out.replace_range(i..end, words);
            }
        }
    }
    // `expected struct ScenarioConfig`, `expected internally tagged enum Reference`: a table.
    for kind in ["internally tagged enum ", "tuple struct ", "struct ", "enum "] {
        let pattern = alloc::format!("expected {kind}");
        while let Some(i) = out.find(&pattern) {
            let start = i + pattern.len();
            let len =
                out[start..].find(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).unwrap_or(out.len() - start);
            out.replace_range(i..start + len, "expected a table");
        }
    }
    // serde writes floats with every digit (`0.000...01` for 1e-300).
    let mut rest = 0;
    while let Some(i) = out[rest..].find("floating point `") {
        let start = rest + i + "floating point `".len();
        let Some(len) = out[start..].find('`') else { break };
        let shown = out[start..start + len].parse::<f64>().map(|v| alloc::format!("{}", crate::params::Shown(v)));
        if let Ok(shown) = shown {
            out.replace_range(start..start + len, &shown);
            rest = start + shown.len();
        } else {
            rest = start + len;
        }
    }
    out.replace("`f64`", "a number").replace("`u8`", "an integer")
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
            learning_cycles: self.learning_cycles,
        }
    }
}

/// A whole configuration file.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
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
    /// Force controller gains (each key defaults to [`crate::defaults::FORCE_CONTROLLER`]).
    #[serde(default = "default_force_controller", deserialize_with = "force_controller_keys")]
    pub force_controller: SmcGains,
    /// The nominal model.
    pub nominal: PlantParams,
    /// Filters.
    #[serde(default)]
    pub filter: FilterParams,
    /// Limits.
    #[serde(default)]
    pub limits: LimitsParams,
    /// Simulator settings.
    #[serde(default)]
    pub simulator: SimulatorParams,
    /// The PID baseline (mode `position_pid`), optional.
    #[serde(default)]
    pub pid: Option<PidParams>,
    /// The learned feed-forward, optional.
    #[serde(default)]
    pub learning: Option<LearningParams>,
    /// The stiffened observer blended above the nominal one (default: none).
    #[serde(default)]
    pub observer_model: Option<ObserverModelParams>,
    /// Scenarios by name.
    #[serde(default, skip_serializing)]
    pub scenario: BTreeMap<String, ScenarioConfig>,
}

impl Config {
    /// Parses and validates a TOML document (including the loop analysis).
    ///
    /// # Errors
    /// The first problem found, naming the key and the reason.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        Self::from_toml_str_analysed(text).map(|(cfg, _)| cfg)
    }

    /// [`Config::from_toml_str`], also returning the loop analysis the validation computed
    /// (the same as [`Config::analysis`], without computing it again).
    ///
    /// # Errors
    /// As [`Config::from_toml_str`].
    pub fn from_toml_str_analysed(text: &str) -> Result<(Self, Analysis), ConfigError> {
        let de =
            toml::Deserializer::parse(text).map_err(|e| ConfigError::Parse(e.to_string().trim_end().to_string()))?;
        let cfg: Config =
            serde_path_to_error::deserialize(de).map_err(|e| parse_error(text, &e.path().to_string(), e.inner()))?;
        if let Ok(table) = text.parse::<toml::Table>() {
            refuse_positional_tables(&table, "")?;
        }
        let analysis = cfg.validate_analysed()?;
        Ok((cfg, analysis))
    }

    /// The settings in effect as a TOML document: every table but `[scenario]`, with
    /// each key the text leaves out at the default it took (docs/config.md). Parsing
    /// it with the text's scenarios added gives this configuration again.
    ///
    /// # Errors
    /// [`ConfigError::Parse`] if a value has no TOML form (never for a validated
    /// configuration, whose numbers are finite; tested).
    pub fn effective_toml(&self) -> Result<alloc::string::String, ConfigError> {
        toml::to_string(self).map_err(|e| ConfigError::Parse(alloc::format!("effective settings: {e}")))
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
        self.validate_analysed().map(|_| ())
    }

    /// [`Config::validate`], returning the loop analysis it checked.
    ///
    /// # Errors
    /// As [`Config::validate`].
    pub fn validate_analysed(&self) -> Result<Analysis, ConfigError> {
        self.plant.validate(Prefix::Plant)?;
        self.rig_params().validate()?;
        self.kernel_params().validate()?;
        for (name, s) in &self.scenario {
            let scenario_error = |error| ConfigError::Scenario { name: name.clone(), error };
            s.scenario()
                .validate_for(self.loop_.sample_time_s)
                .and_then(|()| match s.paper_value {
                    Some(v) if !v.is_finite() => {
                        Err(ParamError { field: "scenario.paper_value", reason: "must be finite", value: v })
                    }
                    _ => Ok(()),
                })
                .map_err(scenario_error)?;
            if s.mode == Mode::PositionPid && self.pid.is_none() {
                return Err(scenario_error(ParamError {
                    field: "scenario.mode",
                    reason: "mode position_pid needs a [pid] table",
                    value: 0.0,
                }));
            }
            if s.mode == Mode::PositionPid && s.compensation {
                return Err(scenario_error(ParamError {
                    field: "scenario.compensation",
                    reason: "mode position_pid is the baseline without the observer's compensation",
                    value: 1.0,
                }));
            }
            if s.learning_cycles > 0 {
                if self.learning.is_none() {
                    return Err(scenario_error(ParamError {
                        field: "scenario.learning_cycles",
                        reason: "learning_cycles needs a [learning] table",
                        value: f64::from(s.learning_cycles),
                    }));
                }
                if !matches!(s.mode, Mode::Position | Mode::PositionPid) {
                    return Err(scenario_error(ParamError {
                        field: "scenario.learning_cycles",
                        reason: "the learned feed-forward needs mode position or position_pid",
                        value: f64::from(s.learning_cycles),
                    }));
                }
                // The table must hold the reference's period.
                if let (Some(l), Some(period_s)) = (self.learning, s.reference.period_s()) {
                    crate::learning::Learning::new(l, self.loop_.sample_time_s, 1.0)
                        .period_for(period_s)
                        .map_err(scenario_error)?;
                }
            }
        }
        let analysis = self.analysis();
        analysis.check()?;
        for (name, s) in &self.scenario {
            if s.learning_cycles == 0 {
                continue;
            }
            let reports =
                learning_convergence(&self.kernel_params(), &self.plant, s.mode, s.compensation, s.feedforward);
            for (plant, r) in ["rig", "small-signal"].into_iter().zip(reports.iter().flatten()) {
                if !r.converges() {
                    return Err(ConfigError::Learning {
                        name: name.clone(),
                        plant,
                        factor: r.convergence_factor,
                        frequency_hz: r.worst_frequency_hz,
                    });
                }
            }
        }
        Ok(analysis)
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
            pid: self.pid,
            learning: self.learning,
            observer_model: self.observer_model,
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
