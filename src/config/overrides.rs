//! `--set section.key=value` command-line overrides applied to the raw TOML table.

use anyhow::{anyhow, bail, Context, Result};
use serde::de::DeserializeOwned;

/// Applies one `a.b.c=value` override. The value is parsed as a TOML value (`3`, `1e-4`,
/// `true`, `"text"`, `[1, 2]`); anything that is not valid TOML is taken as a bare string, so
/// `--set run.device=cuda` works without quotes.
pub fn apply_override(table: &mut toml::Table, item: &str) -> Result<()> {
    let Some((path, raw)) = item.split_once('=') else {
        bail!("expected KEY=VALUE, e.g. optim.lr=3e-4");
    };
    let keys: Vec<&str> = path.trim().split('.').collect();
    if keys.iter().any(|k| k.is_empty()) {
        bail!("bad key path {path:?}");
    }
    let value = parse_value(raw.trim());
    let mut node = table;
    for (i, key) in keys[..keys.len() - 1].iter().enumerate() {
        let entry = node.entry(key.to_string()).or_insert_with(|| toml::Value::Table(Default::default()));
        node = match entry {
            toml::Value::Table(t) => t,
            _ => bail!("`{}` is not a table", keys[..=i].join(".")),
        };
    }
    node.insert(keys[keys.len() - 1].to_string(), value);
    Ok(())
}

/// The options of a command from its `--set <prefix>.key=value` arguments (e.g. `forecast.frames=6`
/// for `pwm forecast`); unknown keys and keys of another prefix are errors naming the argument.
pub fn command_options<T: DeserializeOwned>(prefix: &str, command: &str, sets: &[String]) -> Result<T> {
    let mut table = toml::Table::new();
    for s in sets {
        let item = s.strip_prefix(&format!("{prefix}.")).ok_or_else(|| anyhow!("--set {s}: {command} takes {prefix}.* keys"))?;
        apply_override(&mut table, item).with_context(|| format!("--set {s}"))?;
    }
    serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| anyhow!("--set {prefix}.{}: {}", e.path(), e.inner()))
}

fn parse_value(raw: &str) -> toml::Value {
    let doc = format!("v = {raw}");
    match toml::from_str::<toml::Table>(&doc) {
        Ok(mut t) => t.remove("v").unwrap_or_else(|| toml::Value::String(raw.into())),
        Err(_) => toml::Value::String(raw.into()),
    }
}
