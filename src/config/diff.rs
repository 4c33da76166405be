//! A resolved config as flat `section.key = value` pairs, and the differences between two of
//! them: what ranks compare before they start and what a resume reports as changed.

use anyhow::{Context, Result};

/// One key whose value differs (`None`: the key is absent on that side).
#[derive(Debug, Clone, PartialEq)]
pub struct Change {
    pub key: String,
    pub old: Option<String>,
    pub new: Option<String>,
}

impl std::fmt::Display for Change {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let side = |v: &Option<String>| v.clone().unwrap_or_else(|| "(absent)".into());
        write!(f, "`{}` {} -> {}", self.key, side(&self.old), side(&self.new))
    }
}

/// The leaves of a TOML text as (dotted key, TOML value), in the text's order.
pub fn flat_keys(toml_text: &str) -> Result<Vec<(String, String)>> {
    let table: toml::Table = toml::from_str(toml_text).context("parsing a resolved config")?;
    let mut out = Vec::new();
    flatten("", &table, &mut out);
    Ok(out)
}

fn flatten(prefix: &str, table: &toml::Table, out: &mut Vec<(String, String)>) {
    for (k, v) in table {
        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        match v {
            toml::Value::Table(t) => flatten(&key, t, out),
            other => out.push((key, other.to_string())),
        }
    }
}

/// Keys whose values differ between `old` and `new`, in `old`'s order, then keys only `new` has.
pub fn changes(old: &[(String, String)], new: &[(String, String)]) -> Vec<Change> {
    let find = |side: &[(String, String)], key: &str| side.iter().find(|(k, _)| k == key).map(|(_, v)| v.clone());
    let mut out: Vec<Change> = old
        .iter()
        .filter_map(|(k, v)| {
            let n = find(new, k);
            (n.as_deref() != Some(v.as_str())).then(|| Change { key: k.clone(), old: Some(v.clone()), new: n })
        })
        .collect();
    out.extend(new.iter().filter(|(k, _)| find(old, k).is_none()).map(|(k, v)| Change { key: k.clone(), old: None, new: Some(v.clone()) }));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn changes_name_the_key_and_both_values() {
        let a = flat_keys("[model]\nhidden_size = 32\nnum_heads = 2\n[optim]\nlr = 0.001\n").unwrap();
        let b = flat_keys("[model]\nhidden_size = 32\nnum_heads = 4\n[optim]\nlr = 0.001\nextra = true\n").unwrap();
        let c = changes(&a, &b);
        assert_eq!(c.len(), 2);
        assert_eq!(c[0].to_string(), "`model.num_heads` 2 -> 4");
        assert_eq!(c[1].to_string(), "`optim.extra` (absent) -> true");
        assert!(changes(&a, &a).is_empty());
    }
}
