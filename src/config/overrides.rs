//! `--set section.key=value` command-line overrides applied to the raw TOML table.

use anyhow::{bail, Result};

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

fn parse_value(raw: &str) -> toml::Value {
    let doc = format!("v = {raw}");
    match toml::from_str::<toml::Table>(&doc) {
        Ok(mut t) => t.remove("v").unwrap_or_else(|| toml::Value::String(raw.into())),
        Err(_) => toml::Value::String(raw.into()),
    }
}
