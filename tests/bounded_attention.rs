//! The bounded flash kernel (`model.attention = "bounded"`, csrc/bounded_attention.cu) against
//! the masked SDPA: output and the gradients of q, k, v on layouts with causal runs, frame spans
//! of 7 to 450 tokens, lengths that are not a multiple of the 64-row tile,
//! head dims 32 and 64, each within the bf16 masked SDPA's own error of the fp32 reference; and
//! a model whose attention is bounded as close to the fp32 mask path (hidden states and
//! gradients, on a right-padded batch) as the bf16 mask path is. Also strided inputs (the
//! `[B, L, H, Dh]` views the model passes).
//!
//! Needs a CUDA device and a build with the kernels; elsewhere (CI) each test prints why it
//! skipped and passes. Only the error path for unsupported inputs runs on the CPU.

mod common;

use common::{kernel_gpu, serial};
use pwm::bench::attention::check_bounded;
use pwm::config::AttentionKernel;
use pwm::model::{phi::Phi, PhiConfig};
use pwm::runtime::bounded_attention;
use pwm::sequence::{block_mask, prefix_layout, AttnSpec};
use tch::{Device, Kind, Tensor};

/// A layout of causal runs (`c`), frame spans (`s`) and trailing pads (`p`).
fn spec(parts: &[(char, usize)]) -> AttnSpec {
    let mut s = AttnSpec::new();
    for &(kind, n) in parts {
        match kind {
            's' => s.push_block(n),
            'p' => s.push_pad(n),
            _ => s.push_causal(n),
        }
    }
    s
}

#[test]
fn the_kernel_matches_the_masked_sdpa_forward_and_backward() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    // 200 tokens (3 full tiles + 8 rows), spans that straddle tile edges. (Padded samples are
    // the model test's: pad rows differ from the mask path by design, and this test's upstream
    // gradient reaches every row.)
    let a = spec(&[('c', 10), ('s', 7), ('c', 5), ('s', 40), ('c', 20), ('s', 7), ('s', 7), ('c', 3), ('s', 40), ('c', 61)]);
    let b = spec(&[('s', 40), ('s', 40), ('c', 17), ('s', 7), ('c', 1), ('s', 7), ('c', 88)]);
    // The paper's span lengths: a 450-token context frame and 30-token frames.
    let c = spec(&[('c', 5), ('s', 450), ('s', 30), ('c', 3), ('s', 30), ('s', 30), ('c', 12)]);
    // Plain causal and a single span over everything.
    let d = spec(&[('c', 130)]);
    let e = spec(&[('s', 130)]);
    let cases: [(&[&AttnSpec], i64); 4] = [(&[&a, &b], 3), (&[&c], 2), (&[&d], 1), (&[&e], 1)];
    let mut bad = Vec::new();
    // Each mode sets these switches (docs/ATTENTION.md), in this order:
    // - PWM_BOUNDED_LDMATRIX: the transposed operands through ldmatrix.trans, or 16-bit loads;
    // - PWM_BOUNDED_PREP: the backward's row statistics, dQ conversion and dV layout in pwm's
    //   passes, or in libtorch's ops;
    // - PWM_BOUNDED_WIDE_FWD: the forward in 128-row CTAs, or 64-row ones;
    // - PWM_BOUNDED_DQ_VEC4: dQ in 16-byte atomics (sm_90), or 8-byte ones;
    // - PWM_BOUNDED_WIDE_BWD: the backward in 128-key CTAs, or 64-key ones;
    // - PWM_BOUNDED_FWD_ROWS32: the forward's warps at 32 rows always (2), where the grid is
    //   four waves (1, the default: never at these small shapes), or never (0);
    // - PWM_BOUNDED_ONE_BARRIER: one barrier a backward step (two dS buffers), or two;
    // - PWM_BOUNDED_MASK_SKIP: the backward's bound test left out where no row needs it, or
    //   made everywhere;
    // - PWM_BOUNDED_BWD_PAIRED: the backward's products two at a time, or one at a time;
    // - PWM_BOUNDED_BWD_HOLD_KV: the paired backward's K and V fragments held in registers, or
    //   read at each use;
    // - PWM_BOUNDED_WGMMA: the backward's Sᵀ and dPᵀ through wgmma on sm_90 at Dh 64, or
    //   mma.sync;
    // - PWM_BOUNDED_WGMMA_RS: with it, dV and dK through wgmma too, or mma.sync;
    // - PWM_BOUNDED_WGMMA_FWD: the forward through wgmma on sm_90 at Dh 64 (ahead of the 32-row
    //   warps), or mma.sync;
    // - PWM_BOUNDED_WGMMA_DQ: with dV and dK through wgmma, dQ too, or mma.sync;
    // - PWM_BOUNDED_FWD_OVERLAP: the wgmma forward's softmax beside its O += P V, or after it;
    // - PWM_BOUNDED_BWD_AHEAD: with dQ through wgmma, the next step's Sᵀ and dPᵀ issued behind
    //   dQ, or at the step's start.
    // The first mode is the default but for two switches: the 32-row warps forced (behind the
    // wgmma forward on sm_90) and the forward overlap on (off by default); the last mode is the
    // default on sm_90 exactly. The others take each alternative at least once.
    const SWITCHES: [&str; 16] = [
        "PWM_BOUNDED_LDMATRIX",
        "PWM_BOUNDED_PREP",
        "PWM_BOUNDED_WIDE_FWD",
        "PWM_BOUNDED_DQ_VEC4",
        "PWM_BOUNDED_WIDE_BWD",
        "PWM_BOUNDED_FWD_ROWS32",
        "PWM_BOUNDED_ONE_BARRIER",
        "PWM_BOUNDED_MASK_SKIP",
        "PWM_BOUNDED_BWD_PAIRED",
        "PWM_BOUNDED_BWD_HOLD_KV",
        "PWM_BOUNDED_WGMMA",
        "PWM_BOUNDED_WGMMA_RS",
        "PWM_BOUNDED_WGMMA_FWD",
        "PWM_BOUNDED_WGMMA_DQ",
        "PWM_BOUNDED_FWD_OVERLAP",
        "PWM_BOUNDED_BWD_AHEAD",
    ];
    let modes = [
        "1111121111111111",
        "0111111111111111",
        "1000000000000000",
        "1111021111111111",
        "1111120111111111",
        "1111111111101111",
        "1111120000000000",
        "1111101110000000",
        "1111121111000111",
        "1111121111111000",
        "1111121111111110",
        "1111111111111101",
    ];
    for mode in modes {
        for (name, value) in SWITCHES.iter().zip(mode.chars()) {
            std::env::set_var(name, value.to_string());
        }
        for (i, (specs, heads)) in cases.iter().enumerate() {
            // Contiguous inputs, and the strided [B, L, H, Dh] views the model passes.
            for (head_dim, strided) in bounded_attention::HEAD_DIMS.iter().flat_map(|&d| [(d, false), (d, true)]) {
                let got = check_bounded(specs, *heads, head_dim, device, 7 + i as i64, strided).unwrap();
                let case = format!("switches {mode} case {i} Dh {head_dim} strided {strided}");
                eprintln!("{case}: {got:?}");
                for (what, (&kernel, &mask)) in ["out", "dq", "dk", "dv"].iter().zip(got.bounded.iter().zip(&got.mask)) {
                    // The kernel rounds P and dS to bf16 for the tensor cores as flash kernels
                    // do: within twice the bf16 masked SDPA's error of fp32, plus bf16's last bit.
                    if kernel > 2.0 * mask + 8e-3 {
                        bad.push(format!("{case} {what}: kernel {kernel:.2e} vs bf16 mask {mask:.2e}"));
                    }
                }
            }
        }
    }
    for name in SWITCHES {
        std::env::remove_var(name);
    }
    assert!(bad.is_empty(), "beyond the masked SDPA's error:\n{}", bad.join("\n"));
}

/// Hidden states of a seeded two-layer model (head dim 32) in `kind` on a right-padded
/// prefix-shaped batch, and the gradients of two attention weights, with `model.attention` =
/// `attention`; all as fp32.
fn model_outputs(device: Device, attention: AttentionKernel, kind: Kind) -> Vec<Tensor> {
    let cfg = PhiConfig { vocab_size: 50, hidden_size: 64, num_layers: 2, num_heads: 2, intermediate_size: 128, rotary_dim: 8, max_position_embeddings: 256, attention, ..PhiConfig::paper() };
    tch::manual_seed(3);
    let mut vs = tch::nn::VarStore::new(device);
    let phi = Phi::new(&vs.root(), &cfg).unwrap();
    if kind == Kind::BFloat16 {
        vs.bfloat16();
    }
    let specs = [spec(&[('c', 9), ('s', 30), ('c', 4), ('s', 30), ('s', 30), ('c', 47)]), spec(&[('s', 70), ('c', 9), ('s', 30), ('c', 21), ('p', 20)])];
    let refs: Vec<&AttnSpec> = specs.iter().collect();
    let layout = prefix_layout(&refs, 150).expect("prefix-shaped");
    let mask = block_mask(&refs, 150, device).unwrap();
    let x = (Tensor::randn([2, 150, 64], (Kind::Float, device)) * 0.5).to_kind(kind);
    let h = phi.forward_batch(&x, &mask, Some(&layout)).unwrap();
    // Pad rows (the last 20 of sample 1) differ by design (docs/ATTENTION.md): not compared.
    let real = Tensor::cat(&[h.get(0), h.get(1).narrow(0, 0, 130)], 0).to_kind(Kind::Float);
    let loss = real.square().mean(Kind::Float);
    let vars = vs.variables();
    let params: Vec<&Tensor> = ["model.layers.0.self_attn.q_proj.weight", "model.layers.1.self_attn.v_proj.weight"].iter().map(|n| &vars[*n]).collect();
    let grads = Tensor::run_backward(&[&loss], &params, false, false);
    std::iter::once(real.detach()).chain(grads.iter().map(|g| g.to_kind(Kind::Float))).collect()
}

#[test]
fn a_model_with_bounded_attention_is_as_close_to_fp32_as_the_mask_path() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    // The fp32 mask path is the reference; two bf16 paths differ from each other by both
    // their roundings, so each is compared with the reference instead.
    let reference = model_outputs(device, AttentionKernel::Mask, Kind::Float);
    let mask = model_outputs(device, AttentionKernel::Mask, Kind::BFloat16);
    let bounded = model_outputs(device, AttentionKernel::Bounded, Kind::BFloat16);
    let rel = |a: &Tensor, r: &Tensor| (a - r).abs().max().double_value(&[]) / r.abs().max().double_value(&[]).max(1e-12);
    for (i, what) in ["hidden states", "layer 0 q_proj gradient", "layer 1 v_proj gradient"].iter().enumerate() {
        let (e_bounded, e_mask) = (rel(&bounded[i], &reference[i]), rel(&mask[i], &reference[i]));
        eprintln!("{what}: bounded {e_bounded:.3e}, bf16 mask {e_mask:.3e}");
        assert!(e_bounded <= 2.0 * e_mask + 1e-2, "{what}: bounded {e_bounded:e} from fp32, the bf16 mask path {e_mask:e}");
    }
}

#[test]
fn unsupported_inputs_are_errors_that_say_what_the_kernel_takes() {
    let device = kernel_gpu().unwrap_or(Device::Cpu);
    let q = Tensor::zeros([1, 2, 8, 64], (Kind::Float, device));
    let bounds = bounded_attention::bounds_of(&[vec![(0, 4)]], 8).unwrap().to_device(device);
    let e = bounded_attention::attend(&q, &q, &q, &bounds, 0.125).unwrap_err().to_string();
    assert!(e.contains("CUDA bf16, head dims [32, 64]"), "{e}");
    let wrong = bounded_attention::bounds_of(&[vec![(0, 4)]], 7).unwrap().to_device(device);
    let e = bounded_attention::attend(&q, &q, &q, &wrong, 0.125).unwrap_err().to_string();
    assert!(e.contains("bounds must be int32 [B, L] = [1, 8]"), "{e}");
}
