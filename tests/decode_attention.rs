//! The split-key decode attention kernel (csrc/decode_attention.cu) against the masked SDPA:
//! one query row, the 7 action queries, a 30-token frame and the 32-row limit, causal and
//! bidirectional chunks, pad columns in the cache, a mask shared by the batch or one per sample,
//! head dims 32 and 64; each within twice the bf16 SDPA's own error of the fp32 reference. The
//! cache columns past the filled length hold NaN, so a kernel that read them would fail. And a
//! paper-shaped decoder (head dim 64) whose frame and text steps, graphs and all, give the
//! hidden states of the masked SDPA path, with the projections unpacked and packed (dense and
//! fc2 as one GEMM, the kernel writing into that GEMM's input, and as two).
//!
//! Needs a CUDA device and a build with the kernels; elsewhere (CI) each test prints why it
//! skipped and passes.

mod common;

use common::{kernel_gpu, serial};
use pwm::model::{phi::Phi, ChunkAttention, Decoder, KvCache, PhiConfig};
use pwm::runtime::{decode_attention, fused_ops, row_gemv};
use pwm::sequence::mask::{additive_mask, visibility_mask_at};
use tch::{Device, Kind, Tensor};

/// One case: `b` samples, `h` heads, `t` rows appended after `filled` cached positions of a
/// capacity `m`, head dim `dh`; `pads` cached columns flagged as `[PAD]`; `shared` one mask for
/// the batch.
struct Case {
    b: i64,
    h: i64,
    t: i64,
    m: i64,
    filled: i64,
    dh: i64,
    attn: ChunkAttention,
    pads: &'static [i64],
    shared: bool,
}

/// Max-abs error relative to the reference's max-abs, of the kernel and of the bf16 SDPA.
fn errors(c: &Case, device: Device, seed: i64) -> (f64, f64) {
    tch::manual_seed(seed);
    let bf = (Kind::BFloat16, device);
    let q = Tensor::randn([c.b, c.h, c.t, c.dh], bf);
    let k = Tensor::randn([c.b, c.h, c.m, c.dh], bf);
    let v = Tensor::randn([c.b, c.h, c.m, c.dh], bf);
    let end = c.filled + c.t;
    // Unfilled columns are garbage the mask hides; NaN there fails any kernel that reads them.
    if end < c.m {
        let _ = k.narrow(2, end, c.m - end).fill_(f64::NAN);
        let _ = v.narrow(2, end, c.m - end).fill_(f64::NAN);
    }
    let mb = if c.shared { 1 } else { c.b };
    let pad = Tensor::zeros([mb, c.m], (Kind::Bool, device));
    for &p in c.pads {
        let _ = pad.narrow(1, p, 1).fill_(1);
    }
    // Sample 1 (when there is one and masks are per sample) also hides its first column.
    if !c.shared && c.b > 1 {
        let _ = pad.get(1).narrow(0, 0, 1).fill_(1);
    }
    let rows = Tensor::arange_start(c.filled, end, (Kind::Int64, device));
    let horizon = match c.attn {
        ChunkAttention::Causal => &rows + 1,
        ChunkAttention::Bidirectional => Tensor::full([c.t], end, (Kind::Int64, device)),
    }
    .unsqueeze(0)
    .expand([mb, c.t], false);
    let visible = visibility_mask_at(&horizon, &pad, &rows).unwrap();
    let mask = additive_mask(&visible, Kind::BFloat16).unwrap();
    let kv_end = Tensor::from(end).to_device(device);
    let scale = 1.0 / (c.dh as f64).sqrt();
    let got = decode_attention::attend(&q, &k, &v, &mask, &kv_end, scale).unwrap();
    assert_eq!(got.size(), [c.b, c.h, c.t, c.dh]);
    // Written into the leading columns of a wider buffer (a packed block's output-GEMM input):
    // the same values, the columns past them untouched.
    let width = c.h * c.dh;
    let wide = Tensor::full([c.b, c.t, width + 24], 7.0, bf);
    decode_attention::attend_into(&q, &k, &v, &mask, &kv_end, scale, &wide.narrow(2, 0, width)).unwrap();
    assert!(wide.narrow(2, 0, width).equal(&got.transpose(1, 2).reshape([c.b, c.t, width])), "attend_into wrote other values than attend");
    assert!(wide.narrow(2, width, 24).eq(7.0).all().int64_value(&[]) == 1, "attend_into wrote past its columns");
    // The references see only the filled columns (SDPA would carry the NaN through).
    let (kf, vf, mf) = (k.narrow(2, 0, end), v.narrow(2, 0, end), visible.narrow(3, 0, end));
    let f = |x: &Tensor| x.to_kind(Kind::Float);
    let want = Tensor::scaled_dot_product_attention(&f(&q), &f(&kf), &f(&vf), Some(&additive_mask(&mf, Kind::Float).unwrap()), 0.0, false, None, false);
    let sdpa_bf16 = Tensor::scaled_dot_product_attention(&q, &kf, &vf, Some(&mask.narrow(3, 0, end)), 0.0, false, None, false);
    let rel = |a: &Tensor| (f(a) - &want).abs().max().double_value(&[]) / want.abs().max().double_value(&[]).max(1e-12);
    (rel(&got), rel(&sdpa_bf16))
}

#[test]
fn the_kernel_matches_the_masked_sdpa() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    // On whatever the environment says (it is the default; PWM_DECODE_KERNEL=0 turns it off).
    std::env::set_var("PWM_DECODE_KERNEL", "1");
    let (causal, bidir) = (ChunkAttention::Causal, ChunkAttention::Bidirectional);
    let mut bad = Vec::new();
    // The CUDA-core split kernel (PWM_DECODE_MMA=0) and the tensor-core one (the default), on
    // the same cases.
    for (variant, mma) in [("cuda cores", "0"), ("tensor cores", "1")] {
        std::env::set_var("PWM_DECODE_MMA", mma);
        for dh in decode_attention::HEAD_DIMS {
            let cases = [
                // A text token late in a planning cache (capacity not a multiple of 64).
                Case { b: 1, h: 32, t: 1, m: 1651, filled: 1300, dh, attn: causal, pads: &[], shared: true },
                // A 30-token frame, the filled length mid-split, pad columns in the cache.
                Case { b: 1, h: 8, t: 30, m: 1651, filled: 1010, dh, attn: bidir, pads: &[3, 64, 700], shared: true },
                // The action queries at the very end of the cache.
                Case { b: 1, h: 4, t: 7, m: 200, filled: 193, dh, attn: causal, pads: &[], shared: true },
                // The row limit, a cache shorter than one split, a batch with a mask per sample.
                Case { b: 2, h: 3, t: 32, m: 40, filled: 5, dh, attn: bidir, pads: &[1], shared: false },
                Case { b: 3, h: 2, t: 5, m: 300, filled: 130, dh, attn: causal, pads: &[], shared: true },
                // Either side of the tensor-core kernel's 16-row tile.
                Case { b: 1, h: 4, t: 16, m: 500, filled: 421, dh, attn: bidir, pads: &[100], shared: true },
                Case { b: 1, h: 4, t: 17, m: 500, filled: 64, dh, attn: causal, pads: &[], shared: true },
            ];
            for (i, c) in cases.iter().enumerate() {
                let (kernel, sdpa) = errors(c, device, 11 + i as i64);
                eprintln!("{variant}, Dh {dh} case {i}: kernel {kernel:.2e}, bf16 SDPA {sdpa:.2e}");
                // (a NaN error fails too)
                if kernel.is_nan() || kernel > 2.0 * sdpa + 8e-3 {
                    bad.push(format!("{variant}, Dh {dh} case {i}: kernel {kernel:.2e} vs bf16 SDPA {sdpa:.2e}"));
                }
            }
        }
    }
    std::env::remove_var("PWM_DECODE_MMA");
    std::env::remove_var("PWM_DECODE_KERNEL");
    assert!(bad.is_empty(), "beyond the bf16 SDPA's error:\n{}", bad.join("\n"));
}

/// The hidden states of a seeded two-layer bf16 model (head dim 64) over a decoder: a prefill,
/// two frame steps and a text step, with `PWM_DECODE_KERNEL` = `kernel`, and the q/k/v and
/// fc1 projections packed (`Phi::pack_for_inference`: one GEMM, and the fused decode q/k/v
/// kernel reading its q|k|v columns in place and writing the cache, dense|fc2 as one GEMM
/// unless `PWM_PACK_OUTPUT=0`, each block's residual sum and the next LayerNorm in one kernel)
/// or not; as fp32.
fn decoder_outputs(device: Device, kernel: &str, packed: bool) -> Vec<Tensor> {
    std::env::set_var("PWM_DECODE_KERNEL", kernel);
    // Widths the tensor-core few-row GEMM takes (multiples of 256: q|k|v|fc1 is 1280 x 256,
    // dense|fc2 256 x 768).
    let cfg = PhiConfig { vocab_size: 64, hidden_size: 256, num_layers: 2, num_heads: 4, intermediate_size: 512, rotary_dim: 16, max_position_embeddings: 512, ..PhiConfig::paper() };
    tch::manual_seed(5);
    let mut vs = tch::nn::VarStore::new(device);
    let phi = Phi::new(&vs.root(), &cfg).unwrap();
    vs.bfloat16();
    // The fused decode q/k/v kernel and the fused residual sum + LayerNorm (both on by
    // default) with the packed model, both off without it: the comparison is packed and fused
    // against three GEMMs, two qk kernels, two cache copies and a separate LayerNorm.
    let fused = if packed { "1" } else { "0" };
    std::env::set_var("PWM_DECODE_QKV", fused);
    std::env::set_var("PWM_RESIDUAL_NORM", fused);
    if packed {
        phi.pack_for_inference().unwrap();
        assert!(phi.qkv_packed() && phi.inputs_packed() && phi.outputs_packed());
    }
    let prefill = Tensor::randint(64, [1, 150], (Kind::Int64, device));
    let frame = Tensor::randint(64, [1, 30], (Kind::Int64, device));
    let x_frame = tch::no_grad(|| phi.embed(&frame).unwrap());
    let x_text = tch::no_grad(|| phi.embed(&frame.narrow(1, 0, 1)).unwrap());
    let mut d = Decoder::new(&phi, 300).unwrap();
    let _ = tch::no_grad(|| phi.forward_embeds(&phi.embed(&prefill).unwrap(), None, None, Some(&mut d.cache))).unwrap();
    let mut out = Vec::new();
    for (x, attn) in [(&x_frame, ChunkAttention::Bidirectional), (&x_frame, ChunkAttention::Bidirectional), (&x_text, ChunkAttention::Causal)] {
        out.push(d.step_embeds(x, attn).unwrap().to_kind(Kind::Float));
    }
    std::env::remove_var("PWM_DECODE_KERNEL");
    std::env::remove_var("PWM_DECODE_QKV");
    std::env::remove_var("PWM_RESIDUAL_NORM");
    out
}

#[test]
fn decoder_steps_with_the_kernel_match_the_masked_sdpa_steps() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    // The CUDA-core split kernel first; the tensor-core one (the default) below.
    std::env::set_var("PWM_DECODE_MMA", "0");
    let (with, without) = (decoder_outputs(device, "1", false), decoder_outputs(device, "0", false));
    for (i, (a, b)) in with.iter().zip(&without).enumerate() {
        let rel = (a - b).abs().max().double_value(&[]) / b.abs().max().double_value(&[]).max(1e-12);
        eprintln!("step {i}: kernel vs masked SDPA {rel:.2e}");
        // Two bf16 paths of a two-layer model: a few of bf16's last bits apart.
        assert!(rel < 3e-2, "step {i}: the kernel's hidden states are {rel:e} from the masked SDPA's");
    }
    // The same with packed projections (what the loaders and benchmarks run): the q/k/v GEMM,
    // the fused decode q/k/v kernel writing the cache, against the three GEMMs, the two qk
    // kernels and the two cache copies.
    let (calls_before, norm_calls_before, gemv_before) = (fused_ops::qkv_decode_calls(), fused_ops::add3_layer_norm_calls(), row_gemv::calls());
    // With the few-row GEMM kernels (runtime::row_gemv: the first on by default, the second
    // opt-in) for the two packed GEMMs a layer of the text step (CUDA cores) and of the two
    // 30-row frame steps (tensor cores).
    std::env::set_var("PWM_ROW_GEMV", "1");
    std::env::set_var("PWM_ROW_MMA", "1");
    let packed = decoder_outputs(device, "1", true);
    std::env::remove_var("PWM_ROW_GEMV");
    std::env::remove_var("PWM_ROW_MMA");
    assert!(row_gemv::calls() >= gemv_before + 12, "the packed decoder's steps did not take the few-row GEMMs");
    // Three steps of two layers, each captured once (a warm-up run and the capture record it).
    assert!(fused_ops::qkv_decode_calls() >= calls_before + 6, "the packed decoder's steps did not take the fused decode q/k/v kernel");
    // ... and each block's residual sum (dense's bias a broadcast row: a variable, which says
    // `requires_grad` under no_grad too) in the fused residual-norm kernel, not LayerNorm apart.
    assert!(fused_ops::add3_layer_norm_calls() >= norm_calls_before + 6, "the packed decoder's steps did not take the fused residual sum + LayerNorm");
    for (i, (a, b)) in packed.iter().zip(&with).enumerate() {
        let rel = (a - b).abs().max().double_value(&[]) / b.abs().max().double_value(&[]).max(1e-12);
        eprintln!("step {i}: packed vs unpacked {rel:.2e}");
        assert!(rel < 3e-2, "step {i}: the packed model's hidden states are {rel:e} from the unpacked one's");
    }
    // dense and fc2 as two GEMMs again (PWM_PACK_OUTPUT=0) in the packed model.
    std::env::set_var("PWM_PACK_OUTPUT", "0");
    let two_outputs = decoder_outputs(device, "1", true);
    std::env::remove_var("PWM_PACK_OUTPUT");
    for (i, (a, b)) in two_outputs.iter().zip(&with).enumerate() {
        let rel = (a - b).abs().max().double_value(&[]) / b.abs().max().double_value(&[]).max(1e-12);
        eprintln!("step {i}: packed, dense and fc2 apart, vs unpacked {rel:.2e}");
        assert!(rel < 3e-2, "step {i}: with dense and fc2 apart the hidden states are {rel:e} from the unpacked one's");
    }
    // The tensor-core split kernel (the default; PWM_DECODE_MMA=1 says so explicitly) in the
    // same packed decoder, one-row steps included (PWM_DECODE_ONE_ROW=1), against the masked
    // SDPA's steps.
    std::env::set_var("PWM_DECODE_MMA", "1");
    std::env::set_var("PWM_DECODE_ONE_ROW", "1");
    let mma = decoder_outputs(device, "1", true);
    std::env::remove_var("PWM_DECODE_MMA");
    std::env::remove_var("PWM_DECODE_ONE_ROW");
    for (i, (a, b)) in mma.iter().zip(&without).enumerate() {
        let rel = (a - b).abs().max().double_value(&[]) / b.abs().max().double_value(&[]).max(1e-12);
        eprintln!("step {i}: tensor-core kernel vs masked SDPA {rel:.2e}");
        assert!(rel < 3e-2, "step {i}: the tensor-core kernel's hidden states are {rel:e} from the masked SDPA's");
    }
    // The fixed-step cache exists on the GPU path only through `Decoder`; a plain cache step
    // (prefill, `forward_chunk`) never takes the kernel.
    let cache = KvCache::new(&PhiConfig { num_layers: 1, ..PhiConfig::paper() }, 1, 8, Kind::BFloat16, device).unwrap();
    assert!(cache.fixed_step_end().is_none());
}
