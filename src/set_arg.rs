//! `--set TABLE.FIELD=VALUE`: scenario overrides on the command line. They are the Python
//! API's dotted overrides, applied and validated by the same code
//! (`rats_engine::scenario::ScenarioSource::build`), so an unknown field or a bad value
//! gets the same error, naming the file, the override and the value.

use clap::Args;
use rats_engine::scenario::Override;

/// Scenario overrides.
#[derive(Args, Clone, Debug, Default)]
pub struct SetArgs {
    /// Override a scenario field, e.g. `--set plant.heat_gain=1.0` or
    /// `--set 'rig_model.pointing_mm=[0.32, 0.031]'`: the value is TOML (a bare word is a
    /// string). Repeatable; a later one wins.
    #[arg(long = "set", value_name = "TABLE.FIELD=VALUE", value_parser = parse_set)]
    pub set: Vec<Override>,
}

/// Parses one `TABLE.FIELD=VALUE`.
pub fn parse_set(s: &str) -> Result<Override, String> {
    let (field, value) = s
        .split_once('=')
        .ok_or_else(|| format!("{s:?}: expected TABLE.FIELD=VALUE, e.g. plant.heat_gain=1.0"))?;
    let field = field.trim();
    if field.is_empty() || field.split('.').any(|p| p.trim().is_empty()) {
        return Err(format!(
            "{s:?}: the field must be a dotted path such as plant.heat_gain"
        ));
    }
    let value = value.trim();
    if value.is_empty() {
        return Err(format!("{s:?}: no value after '='"));
    }
    let parsed = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    Ok((field.to_string(), parsed))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_toml_and_bare_words_are_strings() {
        assert_eq!(
            parse_set("plant.heat_gain=1.0").unwrap(),
            ("plant.heat_gain".into(), toml::Value::Float(1.0))
        );
        assert_eq!(parse_set("run.max_shots = 24").unwrap().1, toml::Value::Integer(24));
        assert_eq!(
            parse_set("plant.incidence=false").unwrap().1,
            toml::Value::Boolean(false)
        );
        assert_eq!(
            parse_set("plant.incidence_law=cos_fluence").unwrap().1,
            toml::Value::String("cos_fluence".into())
        );
        let arr = parse_set("rig_model.pointing_mm=[0.32, 0.031]").unwrap().1;
        assert_eq!(arr.as_array().map(Vec::len), Some(2));
        for bad in ["plant.heat_gain", "=1", "plant..x=1", "plant.x="] {
            assert!(parse_set(bad).is_err(), "{bad}");
        }
    }
}
