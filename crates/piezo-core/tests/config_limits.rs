//! Configuration edge cases: limits with named errors, bounded loop analysis,
//! parse errors in the words of the format, and every documented default applied
//! (read from docs/config.md itself).

#![allow(clippy::panic, clippy::unwrap_used, clippy::expect_used)]

use piezo_core::analysis::Analysis;
use piezo_core::config::{Config, DEFAULT_CONFIG_TOML};

/// The default file with the first line starting with `from` replaced by `to`.
fn with_line(from: &str, to: &str) -> String {
    let mut done = false;
    let out: Vec<String> = DEFAULT_CONFIG_TOML
        .lines()
        .map(|l| {
            if !done && l.trim_start().starts_with(from) {
                done = true;
                to.to_string()
            } else {
                l.to_string()
            }
        })
        .collect();
    assert!(done, "no line starts with {from}");
    out.join("\n")
}

fn error_of(text: &str) -> String {
    match Config::from_toml_str(text) {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => e.to_string(),
    }
}

/// The values that hung the eigenvalue routine (issue 11): each is refused by
/// name before the analysis runs.
#[test]
fn extreme_values_are_refused_by_name() {
    for (line, value, key) in [
        ("mass_kg", "1e-300", "plant.mass_kg"),
        ("damping_n_s_per_m", "1e300", "plant.damping_n_s_per_m"),
        ("stiffness_n_per_m", "1e300", "plant.stiffness_n_per_m"),
        ("transformer_ratio_n_per_v", "1e300", "plant.transformer_ratio_n_per_v"),
        ("time_constant_s", "1e-300", "amplifier.time_constant_s"),
        ("compensation_cutoff_hz", "nan", "filter.compensation_cutoff_hz"),
        ("compensation_cutoff_hz", "-inf", "filter.compensation_cutoff_hz"),
        ("c = 9206.0", "1e300", "observer.c"),
        ("sample_time_s", "1e-300", "loop.sample_time_s"),
        ("slew_rate_v_per_s", "inf", "limits.slew_rate_v_per_s"),
    ] {
        let name = line.split(' ').next().unwrap();
        let msg = error_of(&with_line(line, &format!("{name} = {value}")));
        assert!(msg.contains(&format!("`{key}`")) && msg.contains("must be finite"), "{key}: {msg}");
    }
}

/// `loop.delay_s` lies between 0 and one period, `loop.sample_time_s`.
#[test]
fn loop_delay_is_at_most_one_period() {
    let ts = Config::default_config().unwrap().loop_.sample_time_s;
    for ok in [0.0, 0.5 * ts, ts] {
        let text = with_line("sample_time_s", &format!("sample_time_s = {ts:e}\ndelay_s = {ok:e}"));
        match Config::from_toml_str(&text) {
            Ok(cfg) => assert_eq!(cfg.loop_.delay_s, ok),
            // The default gains are chosen for no delay: at one period the loop
            // analysis refuses them (gains for each delay: docs/gains.md), not the range.
            Err(e) => {
                let msg = e.to_string();
                assert!(ok == ts && msg.contains("unstable") && !msg.contains("loop.delay_s"), "delay {ok}: {msg}");
            }
        }
    }
    for bad in ["-1e-9", "2.0e-4", "nan", "inf"] {
        let msg = error_of(&with_line("sample_time_s", &format!("sample_time_s = {ts:e}\ndelay_s = {bad}")));
        assert!(msg.contains("`loop.delay_s`") && msg.contains("loop.sample_time_s"), "{bad}: {msg}");
    }
}

/// The analysis itself returns on any input, finite or not (the eigenvalue
/// iteration is bounded): what the validation would have refused gives a
/// report that is not stable, never a hang.
#[test]
fn analysis_is_bounded_on_any_input() {
    let cfg = Config::default_config().unwrap();
    let base = cfg.kernel_params();
    let plant = cfg.plant;
    let mut cases = Vec::new();
    for v in [1e-300, 1e300, f64::NAN, f64::INFINITY, 0.0, -1.0] {
        let mut k = base;
        k.nominal.mass_kg = v;
        cases.push((v, k, plant));
        let mut k = base;
        k.amplifier.time_constant_s = v;
        cases.push((v, k, plant));
        let mut k = base;
        k.observer.c = v;
        cases.push((v, k, plant));
        let mut k = base;
        k.filter.compensation_cutoff_hz = v;
        cases.push((v, k, plant));
        let mut p = plant;
        p.stiffness_n_per_m = v;
        cases.push((v, base, p));
        let mut p = plant;
        p.damping_n_s_per_m = v;
        cases.push((v, base, p));
    }
    for (i, (v, k, p)) in cases.iter().enumerate() {
        let a = Analysis::new(k, p);
        match a.check() {
            Ok(()) => assert!(!v.is_nan(), "case {i}: a NaN parameter analysed as stable"),
            Err(e) => assert!(e.to_string().contains("loop"), "case {i}: {e}"),
        }
    }
}

#[test]
fn too_long_a_scenario_is_refused_before_any_allocation() {
    let msg = error_of(&with_line("duration_s = 0.4", "duration_s = 1e9"));
    assert!(msg.contains("`scenario.e1_observer_trapezoid.duration_s`") && msg.contains("1e7 periods"), "{msg}");
    let text = DEFAULT_CONFIG_TOML.replacen("duration_s = 0.4\nmetric_from_s = 0.02", "duration_s = 1e-6", 1);
    let msg = error_of(&text);
    assert!(msg.contains("at least one period"), "{msg}");
}

#[test]
fn a_bad_lower_voltage_is_named_as_such() {
    let msg = error_of(&with_line("voltage_min_v", "voltage_min_v = 200.0"));
    assert!(msg.contains("`amplifier.voltage_min_v`") && msg.contains("below amplifier.voltage_max_v"), "{msg}");
    let msg = error_of(&with_line("voltage_min_v", "voltage_min_v = nan"));
    assert!(msg.contains("`amplifier.voltage_min_v`"), "{msg}");
}

#[test]
fn reference_errors_name_the_key() {
    let text = DEFAULT_CONFIG_TOML.replacen("rise_s = 0.04", "rise_s = -0.04", 1);
    let msg = error_of(&text);
    assert!(msg.contains("`scenario.e1_observer_trapezoid.reference.rise_s`"), "{msg}");
    let text = DEFAULT_CONFIG_TOML.replacen("frequency_hz = 5.0 }", "frequency_hz = 5.0, phase_rad = nan }", 1);
    let msg = error_of(&text);
    assert!(msg.contains("reference.phase_rad`"), "{msg}");
    // A position reference of 1 km is outside the position range.
    let text = DEFAULT_CONFIG_TOML.replacen("offset = 24.0e-6", "offset = 1.0e3", 1);
    let msg = error_of(&text);
    assert!(msg.contains("`scenario.e3_closed_loop_compensated.reference.offset`") && msg.contains(" m"), "{msg}");
    let text =
        DEFAULT_CONFIG_TOML.replacen("offset = 100.0, amplitude = 100.0", "offset = 100.0, amplitude = 1e300", 1);
    let msg = error_of(&text);
    assert!(msg.contains("`scenario.e5_force_estimation.external_force.force_n.amplitude`"), "{msg}");
}

/// Type errors inside a reference or an external force (tables tagged by
/// `kind`, which serde reports at the table) name the value's own key.
#[test]
fn reference_type_errors_name_the_full_key() {
    let sine = "reference = { kind = \"sine\", offset = 24.0e-6, amplitude = 24.0e-6, frequency_hz = 5.0 }";
    let ramp = "{ kind = \"ramp\", duration_s = 0.05, from = 0.0, to = 50.0 }";
    let e3 = "scenario.e3_closed_loop_compensated.reference";
    for (from, to, key, words) in [
        (sine, sine.replace("offset = 24.0e-6", "offset = \"x\""), format!("{e3}.offset"), "expected a number"),
        (sine, sine.replace("amplitude = 24.0e-6", "amplitude = true"), format!("{e3}.amplitude"), "boolean"),
        (sine, sine.replace("5.0 }", "[5.0] }"), format!("{e3}.frequency_hz"), "sequence"),
        (
            ramp,
            ramp.replace("duration_s = 0.05", "duration_s = \"a\""),
            "scenario.identification.reference.segments[4].duration_s".to_string(),
            "expected a number",
        ),
        (
            ramp,
            ramp.replace("to = 50.0", "to = {}"),
            "scenario.identification.reference.segments[4].to".to_string(),
            "map",
        ),
        (
            "external_force = { kind = \"prescribed\", force_n = { kind = \"sine\", offset = 100.0",
            "external_force = { kind = \"prescribed\", force_n = { kind = \"sine\", offset = \"100\"".to_string(),
            "scenario.e5_force_estimation.external_force.force_n.offset".to_string(),
            "expected a number",
        ),
    ] {
        assert!(DEFAULT_CONFIG_TOML.contains(from), "{from}");
        let msg = error_of(&DEFAULT_CONFIG_TOML.replacen(from, &to, 1));
        assert!(msg.contains(&format!("`{key}`:")) && msg.contains(words), "{key}: {msg}");
    }
}

#[test]
fn parse_errors_name_the_key_in_the_words_of_the_format() {
    for (line, to, key, words) in [
        ("dac_bits", "dac_bits = 300", "amplifier.dac_bits", "an integer from 0 to 255"),
        ("dac_bits", "dac_bits = 1.5", "amplifier.dac_bits", "an integer from 0 to 255"),
        ("substeps", "substeps = -1", "simulator.substeps", "an integer from 0 to"),
        ("scheme", "scheme = \"euler\"", "simulator.scheme", "expected one of `runge_kutta`, `taylor`, `exponential`"),
        ("scheme", "scheme = 1", "simulator.scheme", "wanted string"),
        ("mass_kg", "mass_kg = \"heavy\"", "plant.mass_kg", "expected a number"),
        ("mass_kg", "", "plant.mass_kg", "required key is missing"),
        ("sample_time_s", "", "loop.sample_time_s", "required key is missing"),
        ("noise_rms_n", "noise_rms_n = true", "sensors.force.noise_rms_n", "expected a number"),
    ] {
        let msg = error_of(&with_line(line, to));
        assert!(msg.contains(&format!("`{key}`")) && msg.contains(words), "{key}: {msg}");
        assert!(msg.contains("line "), "{key}: {msg}");
        for rust in ["u8", "u32", "u64", "f64"] {
            assert!(!msg.contains(&format!("expected {rust}")), "{key}: {msg}");
        }
    }
    let msg = error_of(&with_line("mass_kg", "mass_kg = 3.4e-3\nmass_gramm = 3.4"));
    assert!(msg.contains("mass_gramm") && msg.contains("plant"), "{msg}");
    let msg = error_of("this is [ not toml");
    assert!(msg.contains("line 1"), "{msg}");
}

// --- documented defaults ------------------------------------------------------

/// `(table, key, default)` for every row of docs/config.md whose table has a
/// `default` column; the table is the last `` `[name]` `` named before the
/// table (`NAME` of `[scenario.NAME]` becomes the first shipped scenario).
fn documented_defaults() -> Vec<(String, String, String)> {
    let doc = include_str!("../../../docs/config.md");
    let mut table = String::new();
    let mut default_col: Option<usize> = None;
    let mut rows = Vec::new();
    for line in doc.lines() {
        let t = line.trim();
        if !t.starts_with('|') {
            default_col = None;
            // the last `[name]` mentioned outside a table
            let mut rest = t;
            while let Some(i) = rest.find("`[") {
                let after = &rest[i + 2..];
                if let Some(j) = after.find("]`") {
                    table = after[..j].to_string();
                    rest = &after[j..];
                } else {
                    break;
                }
            }
            continue;
        }
        let cells: Vec<&str> = t.trim_matches('|').split('|').map(str::trim).collect();
        if cells.first() == Some(&"key") {
            default_col = cells.iter().position(|c| *c == "default");
            continue;
        }
        if let (Some(col), Some(key)) = (default_col, cells.first()) {
            if key.starts_with("---") {
                continue;
            }
            let key = key.trim_matches('`').to_string();
            let table = table.replace("scenario.NAME", "scenario.e1_observer_trapezoid");
            rows.push((table, key, cells[col].to_string()));
        }
    }
    rows
}

fn table_at<'a>(root: &'a mut toml::Table, path: &str) -> &'a mut toml::Table {
    let mut t = root;
    for part in path.split('.') {
        t = t.entry(part).or_insert_with(|| toml::Value::Table(toml::Table::new())).as_table_mut().unwrap();
    }
    t
}

#[test]
fn every_documented_default_is_applied() {
    let rows = documented_defaults();
    let tables: std::collections::BTreeSet<&str> = rows.iter().map(|r| r.0.as_str()).collect();
    for needed in
        ["filter", "limits", "simulator", "sensors.voltage", "nominal.hysteresis", "scenario.e1_observer_trapezoid"]
    {
        assert!(tables.contains(needed), "docs/config.md: no defaults found for [{needed}] (have {tables:?})");
    }
    let base: toml::Table = DEFAULT_CONFIG_TOML.parse().unwrap();
    let mut checked = 0;
    for (table, key, default) in &rows {
        let mut removed = base.clone();
        table_at(&mut removed, table).remove(key);
        let removed_text = toml::to_string(&removed).unwrap();
        let full = format!("{table}.{key}");
        if default == "required" {
            let msg = error_of(&removed_text);
            assert!(msg.contains(&format!("`{full}`")), "{full}: {msg}");
            checked += 1;
            continue;
        }
        // `"name"`: a string default (an enumerated key).
        let quoted = default.trim_matches('`');
        let value: toml::Value = match default.parse::<f64>() {
            _ if quoted.len() >= 2 && quoted.starts_with('"') && quoted.ends_with('"') => {
                toml::Value::String(quoted[1..quoted.len() - 1].to_string())
            }
            Ok(v) if default.contains(['.', 'e']) => toml::Value::Float(v),
            Ok(v) => toml::Value::Integer(v as i64),
            Err(_) => match default.as_str() {
                "true" => toml::Value::Boolean(true),
                "false" => toml::Value::Boolean(false),
                _ => {
                    // `none`: the key may be left out
                    assert!(Config::from_toml_str(&removed_text).is_ok(), "{full} (default {default})");
                    continue;
                }
            },
        };
        let mut set = base.clone();
        let t = table_at(&mut set, table);
        // A float default for a key the file writes as a float, an integer for an integer.
        let value = match (t.get(key), value) {
            (Some(toml::Value::Float(_)), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
            (_, v) => v,
        };
        t.insert(key.clone(), value);
        let with_default = Config::from_toml_str(&toml::to_string(&set).unwrap())
            .unwrap_or_else(|e| panic!("{full} = {default}: {e}"));
        let without = Config::from_toml_str(&removed_text).unwrap_or_else(|e| panic!("{full} left out: {e}"));
        assert_eq!(with_default, without, "{full}: documented default {default} not applied");
        checked += 1;
    }
    assert!(checked >= 20, "only {checked} documented defaults checked");
}

#[test]
fn optional_tables_may_be_left_out_whole() {
    let base: toml::Table = DEFAULT_CONFIG_TOML.parse().unwrap();
    for table in ["filter", "limits", "simulator", "force_controller"] {
        let mut t = base.clone();
        t.remove(table);
        let cfg = Config::from_toml_str(&toml::to_string(&t).unwrap());
        assert!(cfg.is_ok(), "[{table}] left out: {:?}", cfg.err());
    }
    // [force_controller]: each key has the documented default on its own.
    let mut t = base.clone();
    table_at(&mut t, "force_controller").remove("d");
    let cfg = Config::from_toml_str(&toml::to_string(&t).unwrap()).unwrap();
    assert_eq!(cfg.force_controller.d, 10_000.0);
    let mut t = base.clone();
    table_at(&mut t, "sensors").remove("voltage");
    let cfg = Config::from_toml_str(&toml::to_string(&t).unwrap()).unwrap();
    assert_eq!((cfg.sensors.voltage.noise_rms_v, cfg.sensors.voltage.adc_bits), (0.0, 16));
}

/// A table written as an array is refused by name (serde alone reads an array into
/// a struct or a tagged enum positionally: `notch_1 = [1199.84, 0.58548, 0.46896]`
/// loaded as a notch, found by the config fuzz test, seed 13).
#[test]
fn a_table_written_as_an_array_is_refused_by_name() {
    let notch = DEFAULT_CONFIG_TOML
        .replace("[pid.notch_1]", "[pid.notch_1_was]")
        .replace("[pid]", "[pid]\nnotch_1 = [1199.84, 0.58548, 0.46896]");
    // (the renamed table is then an unknown one: drop it)
    let start = notch.find("[pid.notch_1_was]").unwrap();
    let end = start + notch[start..].find("\n\n").unwrap();
    let notch = format!("{}{}", &notch[..start], &notch[end..]);
    let e = error_of(&notch);
    assert!(e.contains("`pid.notch_1`") && e.contains("not an array"), "{e}");

    let hysteresis = DEFAULT_CONFIG_TOML.replacen("[plant]", "[plant]\nhysteresis = [0.012, 5e-5, 6e-6]", 1);
    let e = error_of(&hysteresis);
    assert!(e.contains("plant.hysteresis"), "{e}");

    let segment = DEFAULT_CONFIG_TOML.replacen(
        "reference = { kind = \"sequence\", segments = [",
        "reference = { kind = \"sequence\", segments = [[\"constant\", 0.1, 1e-6],",
        1,
    );
    assert_ne!(segment, DEFAULT_CONFIG_TOML);
    let e = error_of(&segment);
    assert!(e.contains("segments[0]"), "{e}");

    // The arrays of the format still load.
    Config::from_toml_str(DEFAULT_CONFIG_TOML).unwrap();
}

/// `Config::effective_toml`: every table but the scenarios with the defaults in
/// effect, which parses back (with the scenarios) to the same configuration, for
/// the shipped file and for each documented default or optional table left out.
#[test]
fn effective_settings_hold_every_default_and_give_the_configuration_again() {
    let base: toml::Table = DEFAULT_CONFIG_TOML.parse().unwrap();
    let mut variants = vec![("the shipped file".to_string(), base.clone())];
    for table in ["filter", "limits", "simulator", "force_controller"] {
        let mut t = base.clone();
        t.remove(table);
        variants.push((format!("[{table}] left out"), t));
    }
    let rows = documented_defaults();
    for (table, key, default) in &rows {
        if default == "required" || table.starts_with("scenario") {
            continue;
        }
        let mut t = base.clone();
        table_at(&mut t, table).remove(key);
        variants.push((format!("{table}.{key} left out"), t));
    }
    for (what, table) in &variants {
        let cfg = Config::from_toml_str(&toml::to_string(table).unwrap()).unwrap_or_else(|e| panic!("{what}: {e}"));
        let effective: toml::Table = cfg.effective_toml().unwrap().parse().unwrap_or_else(|e| panic!("{what}: {e}"));
        assert!(!effective.contains_key("scenario"), "{what}: the scenarios are the text's");
        for (t, key, default) in &rows {
            if default == "required" || t.starts_with("scenario") || default == "none" {
                continue;
            }
            let mut at = &effective;
            for part in t.split('.') {
                at = at.get(part).and_then(toml::Value::as_table).unwrap_or_else(|| panic!("{what}: no [{t}]"));
            }
            assert!(at.contains_key(key), "{what}: {t}.{key} missing from the effective settings");
        }
        let mut back = effective.clone();
        back.insert("scenario".into(), base["scenario"].clone());
        let again = Config::from_toml_str(&toml::to_string(&back).unwrap()).unwrap_or_else(|e| panic!("{what}: {e}"));
        assert_eq!(again, cfg, "{what}: the effective settings give another configuration");
    }
    assert!(variants.len() >= 20, "only {} variants", variants.len());
}
