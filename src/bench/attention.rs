//! `pwm bench attention`: attention for the PWM mask, the masked SDPA (`model.attention =
//! "mask"`) against prefix attention (`"prefix"`, docs/ATTENTION.md), on the batch of `pwm bench
//! train` (the nuScenes planning sequence, ≈1620 tokens, batch 4) with the model's heads (paper:
//! 32 of 64): the largest difference of the output and of dq, dk, dv (relative to the mask
//! path's largest value), and the time of forward + backward of each, with plain causal SDPA
//! (the same FLOPs without the frames' lookahead) as the floor. Exits non-zero when a
//! difference exceeds [`fused::tolerance`].

use super::fused::{self, rel_diff, time_ms};
use super::{emit, print_line, training, Ctx};
use crate::model::prefix::PrefixIndex;
use crate::runtime::prefix_attention;
use crate::sequence::additive_mask;
use anyhow::{bail, Context, Result};
use serde_json::json;
use tch::{Kind, Tensor};

/// Which attention a timed call runs.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Path {
    Mask,
    Prefix,
    Causal,
}

/// Output and the gradients of q, k, v under the upstream gradient `dout`.
fn forward_backward(path: Path, qkv: &[Tensor; 3], dout: &Tensor, mask: &Tensor, index: &PrefixIndex) -> Result<Vec<Tensor>> {
    let [q, k, v] = qkv;
    let out = match path {
        Path::Mask => Tensor::f_scaled_dot_product_attention(q, k, v, Some(mask), 0.0, false, None, false)?,
        Path::Prefix => index.attend(q, k, v)?,
        Path::Causal => Tensor::f_scaled_dot_product_attention(q, k, v, None::<&Tensor>, 0.0, true, None, false)?,
    };
    let loss = out.f_mul(dout)?.f_sum(Kind::Float)?;
    let mut grads = Tensor::f_run_backward(&[&loss], &[q, k, v], false, false)?;
    grads.insert(0, out.detach());
    Ok(grads)
}

/// `pwm bench attention`.
pub fn run(ctx: &Ctx) -> Result<()> {
    if !prefix_attention::compiled() {
        bail!("pwm bench attention needs a build with prefix attention (csrc/prefix_attention.cpp did not compile; see the build warnings)");
    }
    let cfg = ctx.model_config();
    let pb = training::train_batch(ctx)?;
    let b = &pb.batch;
    let (batch, len) = (b.ids_BL.size()[0], b.ids_BL.size()[1]);
    let layout = b.prefix.as_ref().context("the train bench's layout is not prefix-shaped (sequence::mask::prefix_spans), so prefix attention cannot run on it")?;
    let index = PrefixIndex::new(layout, batch, len, ctx.device)?;
    let spans: Vec<usize> = layout.spans.iter().map(Vec::len).collect();
    let mut lengths: Vec<usize> = layout.spans.iter().flatten().map(|s| s.1).collect();
    lengths.sort_unstable();
    lengths.dedup();
    tch::manual_seed(11);
    let shape = [batch, cfg.num_heads, len, cfg.head_dim()];
    let leaf = || -> Result<Tensor> { Ok(Tensor::f_randn(shape, (Kind::Float, ctx.device))?.f_to_kind(ctx.kind)?.set_requires_grad(true)) };
    let qkv = [leaf()?, leaf()?, leaf()?];
    let dout = Tensor::f_randn(shape, (Kind::Float, ctx.device))?.f_to_kind(ctx.kind)?;
    // The model's mask: additive in the activation dtype.
    let mask = additive_mask(&b.mask_B1LL, ctx.kind)?;
    let want = forward_backward(Path::Mask, &qkv, &dout, &mask, &index)?;
    let got = forward_backward(Path::Prefix, &qkv, &dout, &mask, &index)?;
    let diffs = (0..4).map(|i| rel_diff(&got[i], &want[i])).collect::<Result<Vec<_>>>()?;
    let tol = fused::tolerance(ctx.kind);
    let (warm, reps) = (ctx.warmup.max(1) * 3, ctx.steps * 3);
    let mut ms = Vec::new();
    for path in [Path::Mask, Path::Prefix, Path::Causal] {
        ms.push(time_ms(|| forward_backward(path, &qkv, &dout, &mask, &index).map(drop), warm, reps, ctx)?);
    }
    let ok = diffs.iter().all(|d| *d <= tol);
    let label = format!("B{batch} H{} L{len} Dh{} {}", cfg.num_heads, cfg.head_dim(), ctx.dtype());
    emit(
        "attention",
        &ctx.device_name,
        json!({"case": label, "size": ctx.size.name(), "spans_per_sample": spans, "span_lengths": lengths,
               "rel_diff": {"out": diffs[0], "dq": diffs[1], "dk": diffs[2], "dv": diffs[3]}, "tolerance": tol, "ok": ok,
               "fwd_bwd_ms": {"mask": ms[0], "prefix": ms[1], "causal": ms[2]}, "speedup_prefix_over_mask": ms[0] / ms[1]}),
    );
    print_line("");
    print_line(&format!("{:<28} {:>9} {:>9} {:>9} {:>9} {:>7} {:>9} {:>10} {:>10} {:>8}", "case", "out", "dq", "dk", "dv", "tol", "mask ms", "prefix ms", "causal ms", "speedup"));
    print_line(&format!(
        "{:<28} {:>9.2e} {:>9.2e} {:>9.2e} {:>9.2e} {:>7.0e} {:>9.3} {:>10.3} {:>10.3} {:>7.2}x{}",
        label, diffs[0], diffs[1], diffs[2], diffs[3], tol, ms[0], ms[1], ms[2], ms[0] / ms[1], if ok { "" } else { "  FAIL" }
    ));
    if !ok {
        bail!("prefix attention differs from the masked SDPA beyond tolerance {tol:e}: out {:.2e}, dq {:.2e}, dk {:.2e}, dv {:.2e}", diffs[0], diffs[1], diffs[2], diffs[3]);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::BenchArgs;

    #[test]
    fn the_bench_runs_and_agrees_on_the_cpu_at_the_tiny_size() {
        // The tiny model keeps the train bench's sequence layout (frame spans of 30 and 450).
        let args = BenchArgs { size: Some("tiny".into()), steps: Some(1), warmup: Some(0), batch: Some(2), ..BenchArgs::new("attention", "cpu") };
        let ctx = Ctx::new(&args).unwrap();
        let pb = training::train_batch(&ctx).unwrap();
        let layout = pb.batch.prefix.as_ref().expect("the planning layout is prefix-shaped");
        assert!(layout.spans.iter().all(|s| !s.is_empty()), "every sample has frame spans");
        run(&ctx).unwrap();
    }
}
