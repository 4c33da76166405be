//! The fused CUDA kernels against the unfused composition they replace: output and the
//! gradients of x, weight and bias, fp32 and bf16, tiny and paper head sizes, B > 1, shared and
//! per-sample rotary angles (`pwm::bench::fused::accuracy_cases`); the fused residual sum
//! against two adds; the one-kernel AdamW step against the composition of libtorch ops. Also that
//! a model with `model.fused_kernels` on gives the same logits and gradients as with it off; the
//! fused decode q/k/v op (packed projection in, q out, k and v into the cache) and the fused
//! residual sum + LayerNorm (inference, and training's autograd node) against the compositions.
//!
//! Needs a CUDA device and a build with the kernels; elsewhere (CI) each test prints why it
//! skipped and passes.

mod common;

use common::{kernel_gpu, serial};
use pwm::bench::fused::{accuracy_cases, add3_cases, compare, compare_add3, tolerance};
use pwm::runtime::fused_ops;
use tch::{Device, Kind, Tensor};

#[test]
fn qk_norm_rotary_matches_the_composition_forward_and_backward() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    // Both forms of the kernels: the vector one where a case qualifies (the default), then the
    // one-warp-a-row kernels everywhere.
    let mut bad = Vec::new();
    for vector in [true, false] {
        std::env::set_var("PWM_QK_VECTOR", if vector { "1" } else { "0" });
        let before = fused_ops::qk_vector_passes();
        for c in accuracy_cases() {
            let d = compare(&c, device).unwrap();
            eprintln!("vector {vector} {c:?}: {d:?}");
            if d.worst() > tolerance(c.kind) {
                bad.push(format!("vector {vector} {c:?}: {d:?}"));
            }
        }
        let passes = fused_ops::qk_vector_passes() - before;
        // A forward and a backward for each bf16 case of a power-of-two head dim and R % 16 == 0.
        let qualifying = accuracy_cases().iter().filter(|c| c.kind == Kind::BFloat16 && (c.head_dim as u64).is_power_of_two() && c.head_dim >= 8 && c.rotary_dim % 16 == 0).count() as i64;
        let want = if vector { 2 * qualifying } else { 0 };
        if passes != want {
            bad.push(format!("vector {vector}: {passes} passes took the vector kernels, expected {want}"));
        }
    }
    std::env::remove_var("PWM_QK_VECTOR");
    assert!(bad.is_empty(), "beyond tolerance:\n{}", bad.join("\n"));
}

/// The fused decode q/k/v op against the composition it replaces (two qk kernels' maths via
/// `qk_norm::composed`, then `index_copy_` of k and v into the caches): q, and both whole caches
/// (the step's positions written, every other column untouched).
/// `fc1_width` > 0: q|k|v are the leading columns of a wider packed projection (a block's
/// q|k|v|fc1 GEMM), read at that row stride in place, and the same launch writes the GELU of
/// the fc1 columns into the trailing columns of a wider buffer (a packed block's output-GEMM
/// input), checked against `gelu("tanh")` (the last value: its error, and whether it is exact).
#[allow(clippy::type_complexity)]
fn decode_qkv_errors(device: Device, kind: Kind, (b, t, h, dh, r, m, at): (i64, i64, i64, i64, i64, i64, i64), fc1_width: i64) -> (f64, f64, f64, bool, Option<(f64, bool)>) {
    use pwm::model::{qk_norm, rotary};
    tch::manual_seed(21);
    let opts = (Kind::Float, device);
    let d = h * dh;
    let packed = (Tensor::randn([b, t, 3 * d + fc1_width], opts) * 1.5 + 0.3).to_kind(kind);
    let qkv = packed.narrow(2, 0, 3 * d);
    let fc1 = packed.narrow(2, 3 * d, fc1_width);
    let joined = Tensor::full([b, t, d + fc1_width], 9.0, (kind, device));
    let gelu_dest = joined.narrow(2, d, fc1_width);
    let norm = |s: f64| ((Tensor::randn([dh], opts) * 0.5 + s).to_kind(kind), (Tensor::randn([dh], opts) * 0.2).to_kind(kind));
    let (qn, kn) = (norm(1.0), norm(0.8));
    let pos = Tensor::arange(t, (Kind::Int64, device)) + at;
    let angles = rotary::angles(&pos, r, 10000.0, kind).unwrap();
    let k_cache = Tensor::randn([b, h, m, dh], opts).to_kind(kind);
    let v_cache = Tensor::randn([b, h, m, dh], opts).to_kind(kind);
    let (k_ref, v_ref) = (k_cache.copy(), v_cache.copy());
    let q = tch::no_grad(|| {
        fused_ops::qkv_decode(&fused_ops::DecodeQkv {
            qkv: &qkv,
            q_norm: (&qn.0, &qn.1),
            k_norm: (&kn.0, &kn.1),
            eps: 1e-5,
            cos: &angles.cos,
            sin: &angles.sin,
            heads: h,
            rotary_dim: r,
            positions: &pos,
            k_cache: &k_cache,
            v_cache: &v_cache,
            gelu: (fc1_width > 0).then_some((&fc1, &gelu_dest)),
        })
        .unwrap()
    });
    let part = |i: i64| qkv.narrow(2, i * d, d);
    let q_want = qk_norm::composed(&part(0), &qn.0, &qn.1, 1e-5, &angles, h, r).unwrap();
    let k_want = qk_norm::composed(&part(1), &kn.0, &kn.1, 1e-5, &angles, h, r).unwrap();
    let v_want = part(2).view([b, t, h, dh]).transpose(1, 2);
    let (k_ref, v_ref) = (k_ref.index_copy(2, &pos, &k_want), v_ref.index_copy(2, &pos, &v_want));
    let rel = |a: &Tensor, w: &Tensor| {
        let (a, w) = (a.to_kind(Kind::Double), w.to_kind(Kind::Double));
        (a - &w).abs().max().double_value(&[]) / w.abs().max().double_value(&[]).max(1e-12)
    };
    let gelu = (fc1_width > 0).then(|| {
        let want = fc1.gelu("tanh");
        let untouched = joined.narrow(2, 0, d).eq(9.0).all().int64_value(&[]) == 1;
        // The columns before the GELU's must keep their values: an error of 1 flags a stray write.
        (if untouched { rel(&gelu_dest, &want) } else { 1.0 }, gelu_dest.equal(&want))
    });
    (rel(&q, &q_want), rel(&k_cache, &k_ref), rel(&v_cache, &v_ref), v_cache.equal(&v_ref), gelu)
}

#[test]
fn the_fused_decode_qkv_matches_the_composition() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    let mut bad = Vec::new();
    // (B, T, H, Dh, R, cache M, first position): a text token, a paper-size frame, a batch of two.
    for shape in [(1, 1, 32, 64, 32, 1651, 1300), (1, 30, 32, 64, 32, 1651, 1010), (2, 7, 4, 16, 8, 40, 30)] {
        for (kind, fc1_width) in [(Kind::Float, 0), (Kind::BFloat16, 0), (Kind::BFloat16, 4 * shape.2 * shape.3)] {
            let (q, k, v, v_exact, gelu) = decode_qkv_errors(device, kind, shape, fc1_width);
            eprintln!("decode qkv {shape:?} {kind:?} fc1 {fc1_width}: q {q:.2e}, k cache {k:.2e}, v cache {v:.2e} (exact {v_exact}), GELU (error, exact) {gelu:?}");
            if q.max(k) > tolerance(kind) || !v_exact || gelu.is_some_and(|(e, _)| e > tolerance(kind)) {
                bad.push(format!("{shape:?} {kind:?} fc1 {fc1_width}: q {q:e}, k {k:e}, v exact {v_exact}, GELU {gelu:?}"));
            }
        }
    }
    assert!(bad.is_empty(), "beyond tolerance:\n{}", bad.join("\n"));
}

#[test]
fn the_fused_residual_sum_matches_two_adds() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    for c in add3_cases() {
        let (out, grads) = compare_add3(&c, device).unwrap();
        eprintln!("{c:?}: out {out:e}, grads {grads:e}");
        assert!(out <= tolerance(c.kind), "{c:?}: the sum differs by {out:e}");
        // The backward of a sum passes the gradient on unchanged.
        assert_eq!(grads, 0.0, "{c:?}");
    }
    let a = Tensor::ones([2, 3], (Kind::Float, device));
    let e = fused_ops::add3(&a, &a, &Tensor::ones([3, 2], (Kind::Float, device))).unwrap_err().to_string();
    assert!(e.contains("one shape"), "{e}");
}

/// The fused residual sum + LayerNorm (inference) against `add3` then libtorch's LayerNorm:
/// Phi-1.5's width (2048), the widest taken (4096), one not a multiple of the block (100), one
/// and many rows, fp32 and bf16, with `b` a whole summand or one row added to every row (the
/// bias of a block whose two output GEMMs run as one); its refusals; and a tiny model's inference logits with it on
/// (`PWM_RESIDUAL_NORM=1`, the default: each block's sum and the next norm in one kernel) and off
/// (`PWM_RESIDUAL_NORM=0`).
#[test]
fn the_fused_residual_norm_matches_the_sum_then_layer_norm() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    let mut bad = Vec::new();
    let cases = [([1, 1, 2048], Kind::BFloat16, false), ([1, 30, 2048], Kind::BFloat16, false), ([2, 7, 100], Kind::Float, false), ([1, 3, 4096], Kind::BFloat16, false), ([1, 5, 2048], Kind::Float, false), ([1, 30, 2048], Kind::BFloat16, true), ([2, 7, 100], Kind::Float, true)];
    for (shape, kind, broadcast) in cases {
        tch::manual_seed(3);
        let opts = (Kind::Float, device);
        let dim = shape[2];
        let t = |scale: f64, shift: f64| (Tensor::randn(shape, opts) * scale + shift).to_kind(kind);
        let (a, c) = (t(1.0, 0.0), t(2.0, 0.7));
        let b = if broadcast { (Tensor::randn([dim], opts) * 0.5).to_kind(kind) } else { t(0.5, 0.0) };
        assert!(fused_ops::add3_layer_norm_supported(&a, &b, &c, &Tensor::ones([dim], (kind, device))), "{shape:?} {kind:?} broadcast {broadcast}");
        // A summand that is a variable (a bias) says requires_grad even under no_grad: taken
        // there, refused where autograd would record.
        let var = b.copy().set_requires_grad(true);
        assert!(tch::no_grad(|| fused_ops::add3_layer_norm_supported(&a, &var, &c, &Tensor::ones([dim], (kind, device)))), "a variable summand under no_grad");
        assert!(!fused_ops::add3_layer_norm_supported(&a, &var, &c, &Tensor::ones([dim], (kind, device))), "a variable summand with autograd on");
        let w = (Tensor::randn([dim], opts) * 0.3 + 1.0).to_kind(kind);
        let bias = (Tensor::randn([dim], opts) * 0.1).to_kind(kind);
        let (x, h) = tch::no_grad(|| fused_ops::add3_layer_norm(&a, &b, &c, &w, &bias, 1e-5)).unwrap();
        // add3's sum: fp32, a + b + c in that order, rounded once.
        let x_want = (a.to_kind(Kind::Float) + b.to_kind(Kind::Float) + c.to_kind(Kind::Float)).to_kind(kind);
        let h_want = x_want.layer_norm([dim], Some(&w), Some(&bias), 1e-5, false);
        let rel = (h.to_kind(Kind::Double) - h_want.to_kind(Kind::Double)).abs().max().double_value(&[]) / h_want.to_kind(Kind::Double).abs().max().double_value(&[]);
        eprintln!("residual norm {shape:?} {kind:?} broadcast {broadcast}: x exact {}, h {rel:.2e}", x.equal(&x_want));
        if !x.equal(&x_want) || rel > tolerance(kind) {
            bad.push(format!("{shape:?} {kind:?} broadcast {broadcast}: x exact {}, h {rel:e}", x.equal(&x_want)));
        }
    }
    assert!(bad.is_empty(), "beyond tolerance:\n{}", bad.join("\n"));
    let a = Tensor::zeros([1, 2, 8], (Kind::Float, device));
    let e = tch::no_grad(|| fused_ops::add3_layer_norm(&a, &a, &a, &Tensor::ones([4], (Kind::Float, device)), &Tensor::zeros([4], (Kind::Float, device)), 1e-5)).unwrap_err().to_string();
    assert!(e.contains("weight and bias must be [D]"), "{e}");
    let wide = Tensor::zeros([1, 1, 4100], (Kind::Float, device));
    assert!(!fused_ops::add3_layer_norm_supported(&wide, &wide, &wide, &Tensor::ones([4100], (Kind::Float, device))));
    let (rows, short_row) = (Tensor::zeros([1, 2, 8], (Kind::Float, device)), Tensor::zeros([4], (Kind::Float, device)));
    assert!(!fused_ops::add3_layer_norm_supported(&rows, &short_row, &rows, &Tensor::ones([8], (Kind::Float, device))), "a row of the wrong width is no bias");
    let e = tch::no_grad(|| fused_ops::add3_layer_norm(&rows, &short_row, &rows, &Tensor::ones([8], (Kind::Float, device)), &Tensor::zeros([8], (Kind::Float, device)), 1e-5)).unwrap_err().to_string();
    assert!(e.contains("one row [D]"), "{e}");

    let cfg = pwm::model::PhiConfig { vocab_size: 50, hidden_size: 64, num_layers: 3, num_heads: 4, intermediate_size: 128, rotary_dim: 8, max_position_embeddings: 32, fused_kernels: true, ..pwm::model::PhiConfig::paper() };
    tch::manual_seed(8);
    let vs = tch::nn::VarStore::new(device);
    let phi = pwm::model::phi::Phi::new(&vs.root(), &cfg).unwrap();
    let ids = Tensor::from_slice(&[1i64, 4, 9, 2, 7, 3, 8, 5, 6, 11]).view([2, 5]).to(device);
    std::env::set_var("PWM_RESIDUAL_NORM", "0");
    let off = tch::no_grad(|| phi.forward(&ids, None)).unwrap();
    std::env::set_var("PWM_RESIDUAL_NORM", "1");
    let on = tch::no_grad(|| phi.forward(&ids, None));
    std::env::remove_var("PWM_RESIDUAL_NORM");
    let on = on.unwrap();
    assert!(on.allclose(&off, 1e-4, 1e-4, false), "logits differ by {}", (&on - &off).abs().max().double_value(&[]));
}

/// The training residual norm (one autograd node, `fused_ops::add3_layer_norm_train`) against
/// the fp32 composition: x, h and the gradients of the three summands, the norm's weight and its
/// bias, with and without a gradient reaching x from another reader; counted backwards.
#[test]
fn the_training_residual_norm_matches_the_composition_forward_and_backward() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    let opts = (Kind::Float, device);
    // (shape, a gradient at x too): the paper's width, the widest, a small one.
    for (i, (shape, with_dx)) in [([2, 333, 2048], true), ([1, 50, 4096], false), ([3, 7, 64], true)].into_iter().enumerate() {
        tch::manual_seed(30 + i as i64);
        let dim = shape[2];
        let leaf = |scale: f64, shift: f64| (Tensor::randn(shape, opts) * scale + shift).to_kind(Kind::BFloat16).set_requires_grad(true);
        let (a, b, c) = (leaf(1.0, 0.0), leaf(0.5, 0.1), leaf(2.0, 0.7));
        let w = ((Tensor::randn([dim], opts) * 0.3 + 1.0).to_kind(Kind::BFloat16)).set_requires_grad(true);
        let bias = ((Tensor::randn([dim], opts) * 0.1).to_kind(Kind::BFloat16)).set_requires_grad(true);
        let (rx, rh) = (Tensor::randn(shape, opts), Tensor::randn(shape, opts));
        assert!(fused_ops::add3_layer_norm_train_supported(&a, &b, &c, &w), "case {i}");
        let before = fused_ops::residual_norm_backwards();
        let (x, h) = fused_ops::add3_layer_norm_train(&a, &b, &c, &w, &bias, 1e-5).unwrap();
        let loss = (&h * &rh).sum(Kind::Float) + if with_dx { (&x * &rx).sum(Kind::Float) } else { Tensor::zeros([], opts) };
        loss.backward();
        assert_eq!(fused_ops::residual_norm_backwards() - before, 1, "case {i}: the fused backward ran");
        // The composition in fp32 from the same bf16 values, x rounded as add3 rounds it.
        let f = |t: &Tensor| t.detach().to_kind(Kind::Float).set_requires_grad(true);
        let (a32, b32, c32, w32, bias32) = (f(&a), f(&b), f(&c), f(&w), f(&bias));
        let x32 = &a32 + &b32 + &c32;
        let x_rounded = &x32 + (x32.to_kind(Kind::BFloat16).to_kind(Kind::Float) - &x32).detach();
        let h32 = x_rounded.layer_norm([dim], Some(&w32), Some(&bias32), 1e-5, false);
        let loss32 = (&h32 * &rh).sum(Kind::Float) + if with_dx { (&x_rounded * &rx).sum(Kind::Float) } else { Tensor::zeros([], opts) };
        loss32.backward();
        let rel = |got: &Tensor, want: &Tensor| (got.to_kind(Kind::Float) - want).abs().max().double_value(&[]) / want.abs().max().double_value(&[]).max(1e-12);
        let errs = [("x", rel(&x, &x_rounded.detach())), ("h", rel(&h, &h32.detach())), ("da", rel(&a.grad(), &a32.grad())), ("db", rel(&b.grad(), &b32.grad())), ("dc", rel(&c.grad(), &c32.grad())), ("dw", rel(&w.grad(), &w32.grad())), ("dbias", rel(&bias.grad(), &bias32.grad()))];
        eprintln!("training residual norm {shape:?} dx {with_dx}: {}", errs.iter().map(|(n, e)| format!("{n} {e:.2e}")).collect::<Vec<_>>().join(", "));
        for (name, e) in errs {
            // One bf16 rounding (2^-9 of the largest value) and fp32 sums over up to 666 rows.
            assert!(e < 1.2e-2, "case {i}: {name} is {e:e} from the fp32 composition");
        }
    }
    let f32s = Tensor::zeros([1, 2, 8], (Kind::Float, device));
    assert!(!fused_ops::add3_layer_norm_train_supported(&f32s, &f32s, &f32s, &Tensor::ones([8], (Kind::Float, device))), "fp32 goes to the composition");
    let odd = Tensor::zeros([1, 2, 12], (Kind::BFloat16, device));
    let e = fused_ops::add3_layer_norm_train(&odd, &odd, &odd, &Tensor::ones([12], (Kind::BFloat16, device)), &Tensor::zeros([12], (Kind::BFloat16, device)), 1e-5).unwrap_err().to_string();
    assert!(e.contains("multiple of 8"), "{e}");
}

#[test]
fn qk_norm_rotary_rejects_bad_inputs_with_a_message() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    let x = Tensor::zeros([1, 3, 32], (Kind::Float, device));
    let w = Tensor::ones([8], (Kind::Float, device));
    let cs = Tensor::ones([1, 1, 3, 4], (Kind::Float, device));
    // 4 heads of 8, but a weight of the wrong length.
    let e = fused_ops::qk_norm_rotary(&x, &Tensor::ones([16], (Kind::Float, device)), &w, &cs, &cs, 1e-5, 4, 4).unwrap_err().to_string();
    assert!(e.contains("weight and bias must be [Dh]"), "{e}");
    // Mixed dtypes.
    let e = fused_ops::qk_norm_rotary(&x, &w.to_kind(Kind::BFloat16), &w, &cs, &cs, 1e-5, 4, 4).unwrap_err().to_string();
    assert!(e.contains("dtype"), "{e}");
    // Angles of another length.
    let e = fused_ops::qk_norm_rotary(&x, &w, &w, &cs.narrow(2, 0, 2), &cs.narrow(2, 0, 2), 1e-5, 4, 4).unwrap_err().to_string();
    assert!(e.contains("cos and sin must be"), "{e}");
    assert!(fused_ops::qk_norm_rotary(&x, &w, &w, &cs, &cs, 1e-5, 4, 4).is_ok());
}

/// Logits of a tiny seeded model on a fixed batch, and the gradients of two LayerNorm
/// parameters, with `model.fused_kernels` set to `fused`.
fn tiny_model_outputs(device: Device, fused: bool) -> (Tensor, Vec<Tensor>) {
    let cfg = pwm::model::PhiConfig { vocab_size: 50, hidden_size: 64, num_layers: 2, num_heads: 4, intermediate_size: 128, rotary_dim: 8, max_position_embeddings: 32, fused_kernels: fused, ..pwm::model::PhiConfig::paper() };
    let names = ["model.layers.0.self_attn.q_layernorm.weight", "model.layers.1.self_attn.k_layernorm.bias"];
    tch::manual_seed(5);
    let vs = tch::nn::VarStore::new(device);
    let phi = pwm::model::phi::Phi::new(&vs.root(), &cfg).unwrap();
    let vars = vs.variables();
    // Move the LayerNorms off their identity init (weight 1, bias 0), the same way both times:
    // in name order, because `variables()` is a HashMap whose iteration order differs from one
    // map to the next (walking it directly gave the two models different noise, a 0.79 logit
    // gap on the first H100 run that was the test's, not the kernels').
    let mut norms: Vec<&String> = vars.keys().filter(|n| n.contains("layernorm")).collect();
    norms.sort();
    tch::no_grad(|| {
        for name in norms {
            let mut t = vars[name].shallow_clone();
            let noise = Tensor::randn(t.size(), (Kind::Float, device)) * 0.3;
            let _ = t.f_add_(&noise).unwrap();
        }
    });
    let ids = Tensor::from_slice(&[1i64, 4, 9, 2, 7, 3, 8, 5, 6, 11]).view([2, 5]).to(device);
    let logits = phi.forward(&ids, None).unwrap();
    let loss = logits.square().mean(Kind::Float);
    let params: Vec<&Tensor> = names.iter().map(|n| vars.get(*n).unwrap_or_else(|| panic!("no {n}"))).collect();
    let grads = Tensor::run_backward(&[&loss], &params, false, false);
    (logits.detach(), grads)
}

fn assert_same_outputs(a: &(Tensor, Vec<Tensor>), b: &(Tensor, Vec<Tensor>), what: &str) {
    assert!(a.0.allclose(&b.0, 1e-4, 1e-4, false), "{what}: logits differ by {}", (&a.0 - &b.0).abs().max().double_value(&[]));
    for (i, (f, u)) in a.1.iter().zip(&b.1).enumerate() {
        assert!(f.allclose(u, 1e-4, 1e-4, false), "{what}: gradient {i} differs by {}", (f - u).abs().max().double_value(&[]));
    }
}

/// Runs everywhere: the comparison below is only meaningful if building the model twice gives
/// the same model, which is what this checks (on the CPU, where runs are deterministic).
#[test]
fn the_tiny_model_is_rebuilt_identically() {
    let _serial = serial();
    let first = tiny_model_outputs(Device::Cpu, false);
    let second = tiny_model_outputs(Device::Cpu, false);
    assert_same_outputs(&first, &second, "two unfused builds on the CPU");
}

#[test]
fn a_model_with_fused_kernels_matches_one_without() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    assert_same_outputs(&tiny_model_outputs(device, true), &tiny_model_outputs(device, false), "fused vs unfused");
}

/// AdamW over a shard of a flat buffer, `steps` steps with fresh gradients: the master, both
/// moments and the parameters, from the fused kernel (`fused`) or the composition.
fn adamw_run(device: Device, param_kind: Kind, grad_kind: Kind, sharded: bool, fused: bool) -> Vec<Tensor> {
    use pwm::optim::{AdamW, AdamWParams};
    tch::manual_seed(11);
    // Whole: the four-element kernel and its three-element tail. Sharded at an odd offset: the
    // parameter copy is not vector-aligned, so the one-element kernel runs.
    let n = 10_003;
    let params = (Tensor::randn([n], (Kind::Float, device)) * 0.5).to_kind(param_kind);
    let shard = if sharded { 1_001..7_003 } else { 0..n };
    let hp = AdamWParams { beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.1 };
    // Decay ends inside the shard, so both sides of the boundary are checked.
    let mut opt = AdamW::new(hp, &params, 4_321, shard.clone(), sharded);
    opt.fused = fused;
    for step in 0..3 {
        let g = (Tensor::randn([shard.end - shard.start], (Kind::Float, device)) * (0.1 + step as f64)).to_kind(grad_kind);
        // A gradient factor (unscaling × clipping) other than 1 on two of the steps.
        opt.step(3e-3, &g, [1.0, 0.37, 2.5][step], &params).unwrap();
    }
    vec![opt.master_view(&params).copy(), opt.exp_avg.copy(), opt.exp_avg_sq.copy(), params.to_kind(Kind::Float)]
}

#[test]
fn the_fused_adamw_step_matches_the_composition() {
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    let cases = [(Kind::Float, Kind::Float, false), (Kind::Float, Kind::Float, true), (Kind::BFloat16, Kind::BFloat16, false), (Kind::BFloat16, Kind::BFloat16, true), (Kind::Half, Kind::Half, true)];
    for (param_kind, grad_kind, sharded) in cases {
        let (f, u) = (adamw_run(device, param_kind, grad_kind, sharded, true), adamw_run(device, param_kind, grad_kind, sharded, false));
        for (what, (a, b)) in ["master", "exp_avg", "exp_avg_sq", "parameters"].iter().zip(f.iter().zip(&u)) {
            let diff = (a - b).abs().max().double_value(&[]);
            let scale = b.abs().max().double_value(&[]).max(1e-12);
            eprintln!("adamw {param_kind:?} params, {grad_kind:?} grads, sharded {sharded}: {what} differs by {diff:.3e} (max |x| {scale:.3e})");
            // fp32 throughout: only the order of a few roundings differs. The rounded parameter
            // copies may differ by one unit of their dtype where the masters straddle a rounding edge.
            let tol = if *what == "parameters" && param_kind != Kind::Float { 1e-2 } else { 1e-5 };
            assert!(diff <= tol * scale, "{what}: {diff} > {tol} × {scale} ({param_kind:?}, sharded {sharded})");
        }
    }
    // The four-element kernel computes each element as the one-element kernel does: bit-equal.
    for param_kind in [Kind::Float, Kind::BFloat16] {
        let vector = adamw_run(device, param_kind, param_kind, false, true);
        std::env::set_var("PWM_ADAMW_VECTOR", "0");
        let scalar = adamw_run(device, param_kind, param_kind, false, true);
        std::env::remove_var("PWM_ADAMW_VECTOR");
        for (what, (a, b)) in ["master", "exp_avg", "exp_avg_sq", "parameters"].iter().zip(vector.iter().zip(&scalar)) {
            assert!(a.equal(b), "{param_kind:?} {what}: the four-element kernel differs from the one-element kernel");
        }
    }
}

/// The fused per-row cross-entropy (`PWM_FUSED_CE=1`) against libtorch's ops
/// on an fp32 copy (`PWM_FUSED_CE=0`): each row's loss and the logits' gradient under a weighted
/// sum, with ignored rows, on logits that are the first V columns of a wider buffer (the LM
/// head's padded rows: the kernels read and write that pitch) and on plain ones, at the paper's
/// vocabulary and at widths that are not a multiple of 8. The backward must have run the kernel.
#[test]
fn the_fused_cross_entropy_matches_the_composition() {
    use pwm::runtime::cross_entropy;
    use pwm::sequence::IGNORE_INDEX;
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    let mut bad = Vec::new();
    for (rows, vocab, pitch) in [(37, 66690, 66696), (5, 50, 50), (3, 1001, 1008), (4, 7, 9), (1, 4096, 4096)] {
        tch::manual_seed(rows + vocab);
        let buf = (Tensor::randn([rows, pitch], (Kind::Float, device)) * 4.0).to_kind(Kind::BFloat16);
        let mut labels = Tensor::randint(vocab, [rows], (Kind::Int64, device));
        if rows > 2 {
            labels = labels.index_fill(0, &Tensor::from_slice(&[1i64]).to_device(device), IGNORE_INDEX);
        }
        let w = Tensor::rand([rows], (Kind::Float, device)) + 0.5;
        let run = |fused: bool| {
            std::env::set_var("PWM_FUSED_CE", if fused { "1" } else { "0" });
            let leaf = buf.copy().set_requires_grad(true);
            let ce = pwm::loss::per_row_ce(&leaf.narrow(1, 0, vocab), &labels).unwrap();
            (&ce * &w).sum(Kind::Float).backward();
            (ce.detach(), leaf.grad().to_kind(Kind::Float))
        };
        let before = cross_entropy::backward_calls();
        let (ce_fused, grad_fused) = run(true);
        let calls = cross_entropy::backward_calls() - before;
        let (ce_ref, grad_ref) = run(false);
        let ce_err = (&ce_fused - &ce_ref).abs().max().double_value(&[]);
        let grad_err = (&grad_fused - &grad_ref).abs().max().double_value(&[]);
        let grad_scale = grad_ref.abs().max().double_value(&[]);
        let case = format!("rows {rows} vocab {vocab} pitch {pitch}");
        eprintln!("{case}: loss {ce_err:.2e}, grad {grad_err:.2e} of {grad_scale:.2e}, backward kernels {calls}");
        // fp32 maths on both sides from the same bf16 values; the gradients round to bf16 once each.
        if ce_err > 2e-4 * (vocab as f64).ln().max(1.0) || grad_err > 8e-3 * grad_scale {
            bad.push(format!("{case}: loss differs by {ce_err:.2e}, gradient by {grad_err:.2e} (of {grad_scale:.2e})"));
        }
        // Row 1 is ignored where there are more than two (round 51 read it in a one-row case too).
        if rows > 2 {
            let ignored = ce_fused.get(1).double_value(&[]);
            if ignored != 0.0 {
                bad.push(format!("{case}: an ignored row's loss is {ignored}"));
            }
        }
        if calls != 1 {
            bad.push(format!("{case}: {calls} fused backward passes, expected 1"));
        }
    }
    std::env::remove_var("PWM_FUSED_CE");
    assert!(bad.is_empty(), "the fused cross-entropy is off:\n{}", bad.join("\n"));
}

/// The LM head's padded rows (`linear_grad::linear_with_row_alignment`, rows 8 elements apart)
/// into the fused cross-entropy (`PWM_FUSED_CE=1`), whose gradient then comes back in the logits' own pitch and is
/// taken in place (`PWM_PADDED_GRAD_IN_PLACE`, the default) rather than copied into a
/// zero-padded buffer: dx, dW and db against the same head with the copy, and against
/// libtorch's cross-entropy (`PWM_FUSED_CE=0`), at a width that is not a multiple of 8.
#[test]
fn the_lm_head_takes_the_fused_cross_entropy_gradient_in_place() {
    use pwm::runtime::linear_grad;
    let _serial = serial();
    let Some(device) = kernel_gpu() else { return };
    if !linear_grad::compiled() {
        eprintln!("skipped: this build has no linear_grad shim");
        return;
    }
    let (rows, k, n) = (300, 256, 4001);
    tch::manual_seed(17);
    let bf = (Kind::BFloat16, device);
    let x = Tensor::randn([rows, k], bf);
    let w = (Tensor::randn([n, k], (Kind::Float, device)) * 0.05).to_kind(Kind::BFloat16);
    let b = (Tensor::randn([n], (Kind::Float, device)) * 0.1).to_kind(Kind::BFloat16);
    let labels = Tensor::randint(n, [rows], (Kind::Int64, device));
    let run = |fused_ce: bool, in_place: bool| {
        std::env::set_var("PWM_FUSED_CE", if fused_ce { "1" } else { "0" });
        std::env::set_var("PWM_PADDED_GRAD_IN_PLACE", if in_place { "1" } else { "0" });
        let (x, w, b) = (x.detach().set_requires_grad(true), w.detach().set_requires_grad(true), b.detach().set_requires_grad(true));
        let before = linear_grad::padded_gradients_in_place();
        let logits = linear_grad::linear_with_row_alignment(&x, &w, Some(&b), 8).unwrap();
        pwm::loss::per_row_ce(&logits, &labels).unwrap().sum(Kind::Float).backward();
        let taken = linear_grad::padded_gradients_in_place() - before;
        ([x.grad(), w.grad(), b.grad()].map(|g| g.to_kind(Kind::Float)), taken)
    };
    let (in_place, taken) = run(true, true);
    let (copied, not_taken) = run(true, false);
    let (reference, _) = run(false, true);
    std::env::remove_var("PWM_FUSED_CE");
    std::env::remove_var("PWM_PADDED_GRAD_IN_PLACE");
    assert_eq!((taken, not_taken), (1, 0), "the fused gradient taken in place once, and never with the switch off");
    for (i, what) in ["dx", "dW", "db"].iter().enumerate() {
        // The same kernels' values either way: the in-place view must change nothing.
        let same = (&in_place[i] - &copied[i]).abs().max().double_value(&[]);
        assert_eq!(same, 0.0, "{what}: in place and copied differ by {same:e}");
        let scale = reference[i].abs().max().double_value(&[]);
        let err = (&in_place[i] - &reference[i]).abs().max().double_value(&[]);
        eprintln!("{what}: {err:.2e} from libtorch's cross-entropy (of {scale:.2e})");
        assert!(err <= 2e-2 * scale, "{what}: {err:e} from libtorch's cross-entropy (of {scale:e})");
    }
}
