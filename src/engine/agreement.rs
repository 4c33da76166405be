//! Ranks agree before they start: every rank all-gathers its code version, its resolved config
//! (flattened to keys) and its parameter layout, and every rank compares them with rank 0's.
//! A difference stops all ranks alike with a message naming it, before any collective whose
//! size depends on the config (a different `model.hidden_size` would otherwise overrun the
//! broadcast buffers, a different `optim.lr` diverge without a word).

use crate::config::diff::{changes, flat_keys};
use crate::config::Config;
use crate::dist::Communicator;
use crate::optim::FlatParams;
use anyhow::{anyhow, bail, Result};
use serde::{Deserialize, Serialize};

/// What each rank states about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct RankFacts {
    code_version: String,
    config: Vec<(String, String)>,
    layout_digest: String,
    numel: i64,
    padded_len: i64,
    param_dtype: String,
}

/// Fails on every rank when any rank's code, config or parameter layout differs from rank 0's.
pub fn check_ranks_agree(comm: &dyn Communicator, cfg: &Config, flat: &FlatParams, layout_digest: &str) -> Result<()> {
    if comm.world_size() == 1 {
        return Ok(());
    }
    let mine = RankFacts {
        code_version: crate::code_version().into(),
        config: flat_keys(&cfg.to_toml()?)?,
        layout_digest: layout_digest.into(),
        numel: flat.used_len(),
        padded_len: flat.padded_len(),
        param_dtype: format!("{:?}", flat.kind()),
    };
    let gathered = comm.all_gather_bytes(&serde_json::to_vec(&mine)?)?;
    let all = gathered
        .iter()
        .enumerate()
        .map(|(r, b)| serde_json::from_slice::<RankFacts>(b).map_err(|e| anyhow!("rank {r} sent unreadable start-up facts ({e}); are all ranks the same pwm build?")))
        .collect::<Result<Vec<_>>>()?;
    first_disagreement(&all, cfg.dist.zero1).map_or(Ok(()), |msg| bail!("{msg}"))
}

/// The first way a rank differs from rank 0, as a message; `None` when all agree.
fn first_disagreement(all: &[RankFacts], zero1: bool) -> Option<String> {
    let base = &all[0];
    for (r, f) in all.iter().enumerate().skip(1) {
        if f.code_version != base.code_version {
            return Some(format!("ranks run different pwm builds: rank {r} is {}, rank 0 is {}; launch one binary on every rank", f.code_version, base.code_version));
        }
        if let Some(c) = changes(&base.config, &f.config).first() {
            let side = |v: &Option<String>| v.clone().unwrap_or_else(|| "absent".into());
            return Some(format!(
                "ranks were started with different configs: key `{}` is {} on rank {r} but {} on rank 0; every rank must get the same config and --set options",
                c.key,
                side(&c.new),
                side(&c.old)
            ));
        }
        if (&f.layout_digest, f.numel, f.padded_len, &f.param_dtype) != (&base.layout_digest, base.numel, base.padded_len, &base.param_dtype) {
            let what = if zero1 { "ZeRO-1 parameter layout" } else { "parameter layout" };
            return Some(format!(
                "ranks disagree on the {what}: rank {r} has {} parameters ({}, padded to {}, layout {}), rank 0 has {} ({}, padded to {}, layout {}); the optimizer shards cannot line up",
                f.numel,
                f.param_dtype,
                f.padded_len,
                &f.layout_digest[..12.min(f.layout_digest.len())],
                base.numel,
                base.param_dtype,
                base.padded_len,
                &base.layout_digest[..12.min(base.layout_digest.len())]
            ));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts(cfg: &str, numel: i64) -> RankFacts {
        RankFacts { code_version: "v".into(), config: flat_keys(cfg).unwrap(), layout_digest: format!("{numel:016}"), numel, padded_len: numel, param_dtype: "Float".into() }
    }

    #[test]
    fn the_first_difference_is_named() {
        let a = facts("[model]\nhidden_size = 32\n[optim]\nlr = 0.001\n", 10);
        assert_eq!(first_disagreement(&[a.clone(), a.clone()], false), None);
        let b = facts("[model]\nhidden_size = 64\n[optim]\nlr = 0.001\n", 10);
        let m = first_disagreement(&[a.clone(), b], false).unwrap();
        assert!(m.contains("`model.hidden_size` is 64 on rank 1 but 32 on rank 0"), "{m}");
        let c = facts("[model]\nhidden_size = 32\n[optim]\nlr = 0.001\n", 12);
        let m = first_disagreement(&[a, c], true).unwrap();
        assert!(m.contains("ZeRO-1 parameter layout") && m.contains("rank 1 has 12"), "{m}");
    }
}
