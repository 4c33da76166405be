//! `pwm bench attention`: attention for the PWM mask, the masked SDPA (`model.attention =
//! "mask"`) against prefix attention (`"prefix"`) and, on CUDA bf16, the bounded flash kernel
//! (`"bounded"`, docs/ATTENTION.md), on the batch of `pwm bench train` (the nuScenes planning
//! sequence, ≈1650 tokens, batch 4) with the model's heads (paper: 32 of 64): the largest
//! difference of the output and of dq, dk, dv (relative to the mask path's largest value), and
//! the time of forward + backward of each, with plain causal SDPA (the same FLOPs without the
//! frames' lookahead) as the floor. Exits non-zero when a difference exceeds
//! [`fused::tolerance`].
//!
//! [`check_bounded`] is the bounded kernel's accuracy check on any batch of layouts, against
//! fp32 masked SDPA, beside the bf16 masked SDPA's own error (`tests/bounded_attention.rs`).

use super::fused::{self, rel_diff, time_ms};
use super::{emit, print_line, training, Ctx};
use crate::model::prefix::PrefixIndex;
use crate::runtime::{bounded_attention, prefix_attention};
use crate::sequence::{additive_mask, block_mask, prefix_layout, AttnSpec};
use anyhow::{bail, Context, Result};
use serde_json::json;
use tch::{Device, Kind, Tensor};

/// Which attention a timed call runs.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Path {
    Mask,
    Prefix,
    Bounded,
    Causal,
}

/// The kernels' inputs for one layout: the additive mask and both prefix indexes.
struct Routes {
    mask: Tensor,
    prefix: PrefixIndex,
    bounded: Option<PrefixIndex>,
}

/// Output and the gradients of q, k, v under the upstream gradient `dout`.
fn forward_backward(path: Path, qkv: &[Tensor; 3], dout: &Tensor, r: &Routes) -> Result<Vec<Tensor>> {
    let [q, k, v] = qkv;
    let out = match path {
        Path::Mask => Tensor::f_scaled_dot_product_attention(q, k, v, Some(&r.mask), 0.0, false, None, false)?,
        Path::Prefix => r.prefix.attend(q, k, v)?,
        Path::Bounded => r.bounded.as_ref().context("no bounded kernel for these inputs")?.attend(q, k, v)?,
        Path::Causal => Tensor::f_scaled_dot_product_attention(q, k, v, None::<&Tensor>, 0.0, true, None, false)?,
    };
    let loss = out.f_mul(dout)?.f_sum(Kind::Float)?;
    let mut grads = Tensor::f_run_backward(&[&loss], &[q, k, v], false, false)?;
    grads.insert(0, out.detach());
    Ok(grads)
}

/// q, k, v (requiring grad) and an upstream gradient of `shape` `[B, H, L, Dh]` in `kind`,
/// seeded. `strided`: each is the `[B, H, L, Dh]` view of a `[B, L, H, Dh]` tensor, the layout
/// the model hands attention (heads split from the projections, the gradient of the merge).
fn random_inputs(shape: [i64; 4], kind: Kind, device: Device, seed: i64, strided: bool) -> Result<([Tensor; 3], Tensor)> {
    tch::manual_seed(seed);
    let [b, h, l, d] = shape;
    let base = |grad: bool| -> Result<Tensor> {
        let at = if strided { [b, l, h, d] } else { shape };
        let t = Tensor::f_randn(at, (Kind::Float, device))?.f_to_kind(kind)?.set_requires_grad(grad);
        Ok(if strided { t.f_transpose(1, 2)? } else { t })
    };
    // Gradients are taken with respect to these tensors (views, when strided), not their bases.
    let input = || base(true);
    let draw = || base(false);
    let qkv = [input()?, input()?, input()?];
    Ok((qkv, draw()?))
}

/// Relative errors (output, dq, dk, dv) of the bounded kernel and of the bf16 masked SDPA, both
/// against the masked SDPA in fp32 on the same bf16-rounded inputs.
#[derive(Debug, Clone, Copy)]
pub struct BoundedCheck {
    pub bounded: [f64; 4],
    pub mask: [f64; 4],
}

/// [`BoundedCheck`] for a batch of prefix-shaped layouts of one length with `heads` heads of
/// `head_dim` on `device` (which must take the kernel: CUDA, a build with it); `strided` as in
/// [`random_inputs`].
pub fn check_bounded(specs: &[&AttnSpec], heads: i64, head_dim: i64, device: Device, seed: i64, strided: bool) -> Result<BoundedCheck> {
    let len = specs.first().map_or(0, |s| s.len());
    let layout = prefix_layout(specs, len).context("the layouts are not prefix-shaped")?;
    let batch = specs.len() as i64;
    let bounded = PrefixIndex::bounded(&layout, batch, len as i64, device)?;
    let mask_bool = block_mask(specs, len, device)?;
    let (qkv, dout) = random_inputs([batch, heads, len as i64, head_dim], Kind::BFloat16, device, seed, strided)?;
    let fp32 = |t: &Tensor| -> Result<Tensor> { Ok(t.f_detach()?.f_to_kind(Kind::Float)?.set_requires_grad(true)) };
    let qkv32 = [fp32(&qkv[0])?, fp32(&qkv[1])?, fp32(&qkv[2])?];
    let dout32 = dout.f_to_kind(Kind::Float)?;
    let routes = |kind: Kind| -> Result<Routes> {
        Ok(Routes { mask: additive_mask(&mask_bool, kind)?, prefix: PrefixIndex::new(&layout, batch, len as i64, device)?, bounded: None })
    };
    let reference = forward_backward(Path::Mask, &qkv32, &dout32, &routes(Kind::Float)?)?;
    let mask = forward_backward(Path::Mask, &qkv, &dout, &routes(Kind::BFloat16)?)?;
    let got = forward_backward(Path::Bounded, &qkv, &dout, &Routes { bounded: Some(bounded), ..routes(Kind::BFloat16)? })?;
    let errs = |x: &[Tensor]| -> Result<[f64; 4]> { Ok([rel_diff(&x[0], &reference[0])?, rel_diff(&x[1], &reference[1])?, rel_diff(&x[2], &reference[2])?, rel_diff(&x[3], &reference[3])?]) };
    Ok(BoundedCheck { bounded: errs(&got)?, mask: errs(&mask)? })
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
    let spans: Vec<usize> = layout.spans.iter().map(Vec::len).collect();
    let mut lengths: Vec<usize> = layout.spans.iter().flatten().map(|s| s.1).collect();
    lengths.sort_unstable();
    lengths.dedup();
    let shape = [batch, cfg.num_heads, len, cfg.head_dim()];
    let (qkv, dout) = random_inputs(shape, ctx.kind, ctx.device, 11, false)?;
    let with_bounded = bounded_attention::supported(ctx.device, ctx.kind, cfg.head_dim());
    let routes = Routes {
        // The model's mask: additive in the activation dtype.
        mask: additive_mask(&b.mask_B1LL, ctx.kind)?,
        prefix: PrefixIndex::new(layout, batch, len, ctx.device)?,
        bounded: if with_bounded { Some(PrefixIndex::bounded(layout, batch, len, ctx.device)?) } else { None },
    };
    let want = forward_backward(Path::Mask, &qkv, &dout, &routes)?;
    let diffs_of = |path: Path| -> Result<Vec<f64>> {
        let got = forward_backward(path, &qkv, &dout, &routes)?;
        (0..4).map(|i| rel_diff(&got[i], &want[i])).collect()
    };
    let mut paths = vec![Path::Prefix];
    if with_bounded {
        paths.push(Path::Bounded);
    }
    let diffs = paths.iter().map(|&p| diffs_of(p)).collect::<Result<Vec<_>>>()?;
    let tol = fused::tolerance(ctx.kind);
    let (warm, reps) = (ctx.warmup.max(1) * 3, ctx.steps * 3);
    let time = |path: Path| time_ms(|| forward_backward(path, &qkv, &dout, &routes).map(drop), warm, reps, ctx);
    let (mask_ms, causal_ms) = (time(Path::Mask)?, time(Path::Causal)?);
    let ms = paths.iter().map(|&p| time(p)).collect::<Result<Vec<_>>>()?;
    let ok = diffs.iter().flatten().all(|d| *d <= tol);
    let label = format!("B{batch} H{} L{len} Dh{} {}", cfg.num_heads, cfg.head_dim(), ctx.dtype());
    let name = |p: Path| if p == Path::Prefix { "prefix" } else { "bounded" };
    let per_path: serde_json::Map<String, serde_json::Value> = paths
        .iter()
        .zip(&diffs)
        .zip(&ms)
        .map(|((&p, d), &t)| (name(p).to_string(), json!({"rel_diff": {"out": d[0], "dq": d[1], "dk": d[2], "dv": d[3]}, "fwd_bwd_ms": t, "speedup_over_mask": mask_ms / t})))
        .collect();
    emit(
        "attention",
        &ctx.device_name,
        json!({"case": label, "size": ctx.size.name(), "spans_per_sample": spans, "span_lengths": lengths, "tolerance": tol, "ok": ok,
               "fwd_bwd_ms": {"mask": mask_ms, "causal": causal_ms}, "paths": per_path}),
    );
    print_line("");
    print_line(&format!("{:<28} {:<8} {:>9} {:>9} {:>9} {:>9} {:>7} {:>9} {:>9} {:>10} {:>8}", "case", "path", "out", "dq", "dk", "dv", "tol", "mask ms", "path ms", "causal ms", "speedup"));
    for ((&p, d), &t) in paths.iter().zip(&diffs).zip(&ms) {
        print_line(&format!(
            "{:<28} {:<8} {:>9.2e} {:>9.2e} {:>9.2e} {:>9.2e} {:>7.0e} {:>9.3} {:>9.3} {:>10.3} {:>7.2}x{}",
            label, name(p), d[0], d[1], d[2], d[3], tol, mask_ms, t, causal_ms, mask_ms / t, if d.iter().all(|x| *x <= tol) { "" } else { "  FAIL" }
        ));
    }
    if !ok {
        bail!("an attention path differs from the masked SDPA beyond tolerance {tol:e}: {per_path:?}");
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
