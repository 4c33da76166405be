//! `pwm bench fused`: each fused CUDA kernel against the unfused composition it replaces, on a
//! GPU: the largest difference of the output and of every gradient (relative to the largest
//! value of the composition's), and the time of forward + backward of both at the paper's
//! shapes. Exits non-zero when a difference exceeds [`tolerance`]; `tests/fused_ops.rs` runs the
//! same comparison on the accuracy cases.
//!
//! Ops: qk-LayerNorm + rotary (`model::qk_norm`), paper shape B4, L1621, H32, Dh64, R32; the
//! blocks' residual sum `attn + mlp + x`, paper shape B4, L1621, D2048.

use super::{emit, print_line, Ctx};
use crate::model::qk_norm;
use crate::model::rotary::{self, RotaryAngles};
use crate::runtime::fused_ops;
use anyhow::{bail, Result};
use serde_json::json;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// One input shape of the qk-norm rotary op.
#[derive(Debug, Clone, Copy)]
pub struct QkCase {
    pub batch: i64,
    pub seq: i64,
    pub heads: i64,
    pub head_dim: i64,
    pub rotary_dim: i64,
    /// cos / sin `[B, 1, L, R]` (per-sample positions) instead of `[1, 1, L, R]`.
    pub per_sample_angles: bool,
    /// x is the middle third of a `[B, L, 3 H*Dh]` tensor (the k columns of a packed q|k|v
    /// projection, `model::packing`): rows 3 H*Dh apart, read in place by the kernel.
    pub strided_x: bool,
    pub kind: Kind,
}

impl QkCase {
    /// The paper's attention: batch 4 of the 1621-token fine-tuning sequence, 32 heads of 64.
    pub fn paper(kind: Kind) -> Self {
        Self { batch: 4, seq: 1621, heads: 32, head_dim: 64, rotary_dim: 32, per_sample_angles: false, strided_x: false, kind }
    }

    fn label(&self) -> String {
        let angles = if self.per_sample_angles { "B" } else { "1" };
        let x = if self.strided_x { " x[..3D]" } else { "" };
        format!("B{} L{} H{} Dh{} R{} cos[{angles}]{x} {}", self.batch, self.seq, self.heads, self.head_dim, self.rotary_dim, super::dtype_name(self.kind))
    }
}

/// The accuracy cases: the tiny test heads (Dh 16, R 8), the paper's (Dh 64, R 32), the
/// largest head dim, a head dim that is no multiple of 32 and no rotary at all, head dims the
/// vector kernels take (8 to 256) and ones they leave to the one-warp-a-row kernels, with shared and
/// per-sample angles, in fp32 and bf16, plus the paper shape in bf16; and x read in place as
/// the k columns of a packed q|k|v projection (small, and a paper-size decode chunk).
pub fn accuracy_cases() -> Vec<QkCase> {
    // The first four take the bf16 kernels' vector form (csrc/fused_qk_vec.cuh) too: rotation
    // partners 1, 2 and 4 lanes away, one lane and 32 lanes a row, no rotation.
    let shapes = [
        (2, 9, 4, 32, 16, true),
        (2, 33, 3, 64, 32, true),
        (3, 5, 2, 256, 64, false),
        (2, 7, 2, 8, 0, true),
        (1, 5, 3, 128, 0, false),
        (2, 7, 4, 16, 8, true),
        (1, 9, 2, 16, 8, false),
        (2, 6, 2, 40, 0, true),
        (1, 4, 1, 24, 24, false),
    ];
    let mut cases = Vec::new();
    for kind in [Kind::Float, Kind::BFloat16] {
        for (batch, seq, heads, head_dim, rotary_dim, per_sample_angles) in shapes {
            cases.push(QkCase { batch, seq, heads, head_dim, rotary_dim, per_sample_angles, strided_x: false, kind });
        }
        cases.push(QkCase { batch: 2, seq: 7, heads: 4, head_dim: 16, rotary_dim: 8, per_sample_angles: true, strided_x: true, kind });
    }
    cases.push(QkCase::paper(Kind::BFloat16));
    // A decode step's k of the packed projection: one frame chunk at batch 1.
    cases.push(QkCase { batch: 1, seq: 30, strided_x: true, ..QkCase::paper(Kind::BFloat16) });
    cases
}

/// Largest allowed difference, relative to the composition's largest magnitude: fp32 differs
/// only in summation order; bf16/fp16 round once in the kernel but after every op in the
/// composition, a few units of the last place.
pub fn tolerance(kind: Kind) -> f64 {
    match kind {
        Kind::Float => 1e-4,
        Kind::Half => 1e-2,
        _ => 3e-2,
    }
}

/// Differences of the fused op from the composition, each relative to the composition's max |value|.
#[derive(Debug, Clone, Copy)]
pub struct QkDiffs {
    pub out: f64,
    pub dx: f64,
    pub dweight: f64,
    pub dbias: f64,
}

impl QkDiffs {
    pub fn worst(&self) -> f64 {
        self.out.max(self.dx).max(self.dweight).max(self.dbias)
    }
}

/// Seeded inputs of one case on `device`: x, weight, bias (leaves requiring grad), the angles
/// and an upstream gradient.
struct QkInputs {
    x: Tensor,
    weight: Tensor,
    bias: Tensor,
    angles: RotaryAngles,
    grad: Tensor,
}

fn inputs(c: &QkCase, device: Device) -> Result<QkInputs> {
    tch::manual_seed(7);
    let opts = (Kind::Float, device);
    let d = c.heads * c.head_dim;
    // Non-zero means and non-unit scales, so a wrong statistic cannot hide.
    let x = if c.strided_x {
        let qkv = (Tensor::f_randn([c.batch, c.seq, 3 * d], opts)? * 1.5 + 0.3).f_to_kind(c.kind)?.set_requires_grad(true);
        qkv.f_narrow(2, d, d)?
    } else {
        (Tensor::f_randn([c.batch, c.seq, d], opts)? * 1.5 + 0.3).f_to_kind(c.kind)?.set_requires_grad(true)
    };
    let weight = (Tensor::f_randn([c.head_dim], opts)? * 0.5 + 1.0).f_to_kind(c.kind)?.set_requires_grad(true);
    let bias = (Tensor::f_randn([c.head_dim], opts)? * 0.2).f_to_kind(c.kind)?.set_requires_grad(true);
    // Positions past the sequence start, different per sample when the angles are per sample.
    let base = Tensor::f_arange(c.seq, (Kind::Int64, device))?;
    let positions = if c.per_sample_angles { base.f_unsqueeze(0)?.f_add(&(Tensor::f_arange(c.batch, (Kind::Int64, device))?.f_unsqueeze(1)? * 37))? } else { base + 11 };
    let angles = rotary::angles(&positions, c.rotary_dim, 10000.0, c.kind)?;
    let grad = Tensor::f_randn([c.batch, c.heads, c.seq, c.head_dim], opts)?.f_to_kind(c.kind)?;
    Ok(QkInputs { x, weight, bias, angles, grad })
}

const EPS: f64 = 1e-5;

fn run_op(c: &QkCase, i: &QkInputs, fused: bool) -> Result<Tensor> {
    if fused {
        fused_ops::qk_norm_rotary(&i.x, &i.weight, &i.bias, &i.angles.cos, &i.angles.sin, EPS, c.heads, c.rotary_dim)
    } else {
        qk_norm::composed(&i.x, &i.weight, &i.bias, EPS, &i.angles, c.heads, c.rotary_dim)
    }
}

/// Output and the gradients of x, weight and bias under the upstream gradient.
fn forward_backward(c: &QkCase, i: &QkInputs, fused: bool) -> Result<Vec<Tensor>> {
    let out = run_op(c, i, fused)?;
    if out.size() != [c.batch, c.heads, c.seq, c.head_dim] {
        bail!("{}: output shape {:?}", c.label(), out.size());
    }
    let loss = out.f_mul(&i.grad)?.f_sum(Kind::Float)?;
    let mut grads = Tensor::f_run_backward(&[&loss], &[&i.x, &i.weight, &i.bias], false, false)?;
    grads.insert(0, out.detach());
    Ok(grads)
}

/// max |a - reference| / max |reference|.
pub(super) fn rel_diff(a: &Tensor, reference: &Tensor) -> Result<f64> {
    let r = reference.f_to_kind(Kind::Double)?;
    let diff = a.f_to_kind(Kind::Double)?.f_sub(&r)?.f_abs()?.f_max()?.f_double_value(&[])?;
    let scale = r.f_abs()?.f_max()?.f_double_value(&[])?.max(1e-12);
    Ok(diff / scale)
}

/// The fused op against the composition on `device` (which must have the fused kernels).
pub fn compare(c: &QkCase, device: Device) -> Result<QkDiffs> {
    let i = inputs(c, device)?;
    let f = forward_backward(c, &i, true)?;
    let r = forward_backward(c, &i, false)?;
    Ok(QkDiffs { out: rel_diff(&f[0], &r[0])?, dx: rel_diff(&f[1], &r[1])?, dweight: rel_diff(&f[2], &r[2])?, dbias: rel_diff(&f[3], &r[3])? })
}

/// The residual sum `attn + mlp + x` of shape `[B, L, D]`.
#[derive(Debug, Clone, Copy)]
pub struct Add3Case {
    pub shape: [i64; 3],
    pub kind: Kind,
}

impl Add3Case {
    fn label(&self) -> String {
        format!("add3 {:?} {}", self.shape, super::dtype_name(self.kind))
    }
}

/// A small shape in fp32 and bf16, and the paper's residual stream (B4, L1621, D2048) in bf16.
pub fn add3_cases() -> Vec<Add3Case> {
    vec![Add3Case { shape: [2, 7, 64], kind: Kind::Float }, Add3Case { shape: [2, 7, 64], kind: Kind::BFloat16 }, Add3Case { shape: [4, 1621, 2048], kind: Kind::BFloat16 }]
}

/// Three seeded summands (leaves requiring grad) and an upstream gradient.
fn add3_inputs(c: &Add3Case, device: Device) -> Result<[Tensor; 4]> {
    tch::manual_seed(9);
    let t = || -> Result<Tensor> { Ok(Tensor::f_randn(c.shape, (Kind::Float, device))?.f_to_kind(c.kind)?) };
    Ok([t()?.set_requires_grad(true), t()?.set_requires_grad(true), t()?.set_requires_grad(true), t()?])
}

/// The sum and the gradients of the three summands.
fn add3_forward_backward(i: &[Tensor; 4], fused: bool) -> Result<Vec<Tensor>> {
    let out = if fused { fused_ops::add3(&i[0], &i[1], &i[2])? } else { i[0].f_add(&i[1])?.f_add(&i[2])? };
    let loss = out.f_mul(&i[3])?.f_sum(Kind::Float)?;
    let mut grads = Tensor::f_run_backward(&[&loss], &[&i[0], &i[1], &i[2]], false, false)?;
    grads.insert(0, out.detach());
    Ok(grads)
}

/// (out, largest gradient difference) of the fused sum against two adds, relative as in [`compare`].
pub fn compare_add3(c: &Add3Case, device: Device) -> Result<(f64, f64)> {
    let i = add3_inputs(c, device)?;
    let f = add3_forward_backward(&i, true)?;
    let r = add3_forward_backward(&i, false)?;
    let mut grads = 0f64;
    for k in 1..4 {
        grads = grads.max(rel_diff(&f[k], &r[k])?);
    }
    Ok((rel_diff(&f[0], &r[0])?, grads))
}

/// Mean milliseconds of `reps` calls of `step` (after `warmup`), synchronised.
pub(super) fn time_ms(mut step: impl FnMut() -> Result<()>, warmup: usize, reps: usize, ctx: &Ctx) -> Result<f64> {
    for _ in 0..warmup {
        step()?;
    }
    ctx.sync();
    let t = Instant::now();
    for _ in 0..reps {
        step()?;
    }
    ctx.sync();
    Ok(t.elapsed().as_secs_f64() * 1e3 / reps as f64)
}

/// One line of the table; `None` prints `-`.
struct Row {
    label: String,
    diffs: [Option<f64>; 4],
    tol: f64,
    ms: Option<(f64, f64)>,
}

impl Row {
    fn ok(&self) -> bool {
        self.diffs.iter().flatten().all(|d| *d <= self.tol)
    }

    fn render(&self) -> String {
        let d = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2e}"));
        let (f, u, x) = match self.ms {
            Some((f, u)) => (format!("{f:.3}"), format!("{u:.3}"), format!("{:.2}x", u / f)),
            None => ("-".into(), "-".into(), "-".into()),
        };
        format!(
            "{:<40} {:>9} {:>9} {:>9} {:>9} {:>7.0e} {:>9} {:>10} {:>7}{}",
            self.label, d(self.diffs[0]), d(self.diffs[1]), d(self.diffs[2]), d(self.diffs[3]), self.tol, f, u, x, if self.ok() { "" } else { "  FAIL" }
        )
    }

    fn json(&self, op: &str) -> serde_json::Value {
        json!({"op": op, "case": self.label, "rel_diff": {"out": self.diffs[0], "grad_in": self.diffs[1], "dweight": self.diffs[2], "dbias": self.diffs[3]},
               "tolerance": self.tol, "ok": self.ok(), "fwd_bwd_ms": self.ms.map(|(f, u)| json!({"fused": f, "unfused": u}))})
    }
}

/// `pwm bench fused`.
pub fn run(ctx: &Ctx) -> Result<()> {
    if !fused_ops::fused_available(ctx.device) {
        bail!("pwm bench fused needs a CUDA device and a build with the fused kernels (device {:?}, compiled in: {})", ctx.device, fused_ops::compiled());
    }
    // fwd+bwd time at the paper shapes only; the small cases are launch-bound.
    let (warm, reps) = (ctx.warmup.max(1) * 5, ctx.steps * 10);
    let paper = QkCase::paper(Kind::BFloat16).label();
    let mut rows = Vec::new();
    for c in accuracy_cases() {
        let d = compare(&c, ctx.device)?;
        let ms = if c.label() == paper {
            let i = inputs(&c, ctx.device)?;
            let f = time_ms(|| forward_backward(&c, &i, true).map(drop), warm, reps, ctx)?;
            let u = time_ms(|| forward_backward(&c, &i, false).map(drop), warm, reps, ctx)?;
            Some((f, u))
        } else {
            None
        };
        let row = Row { label: format!("qk_norm_rotary {}", c.label()), diffs: [Some(d.out), Some(d.dx), Some(d.dweight), Some(d.dbias)], tol: tolerance(c.kind), ms };
        emit("fused", &ctx.device_name, row.json("qk_norm_rotary"));
        rows.push(row);
    }
    for c in add3_cases() {
        let (out, grads) = compare_add3(&c, ctx.device)?;
        let ms = if c.shape[1] == QkCase::paper(c.kind).seq {
            let i = add3_inputs(&c, ctx.device)?;
            Some((time_ms(|| add3_forward_backward(&i, true).map(drop), warm, reps, ctx)?, time_ms(|| add3_forward_backward(&i, false).map(drop), warm, reps, ctx)?))
        } else {
            None
        };
        let row = Row { label: c.label(), diffs: [Some(out), Some(grads), None, None], tol: tolerance(c.kind), ms };
        emit("fused", &ctx.device_name, row.json("add3"));
        rows.push(row);
    }
    // The table after the JSON lines, for reading. Differences: max |fused - unfused| / max
    // |unfused|; "d in": the input gradient (dx, or the largest of the three summands').
    print_line("");
    print_line(&format!("{:<40} {:>9} {:>9} {:>9} {:>9} {:>7} {:>9} {:>10} {:>7}", "case", "out", "d in", "dweight", "dbias", "tol", "fused ms", "unfused ms", "speedup"));
    for r in &rows {
        print_line(&r.render());
    }
    let failed: Vec<&str> = rows.iter().filter(|r| !r.ok()).map(|r| r.label.as_str()).collect();
    if !failed.is_empty() {
        bail!("fused kernels differ from the composition beyond tolerance in {} case(s): {}", failed.len(), failed.join("; "));
    }
    Ok(())
}
