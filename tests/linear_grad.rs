//! The training linear layer of csrc/linear_grad.cpp on a GPU, in bf16: an output width that is
//! not a multiple of 8 (the LM head's vocabulary) padded to one inside, its forward and its
//! backward (dx, dW accumulated into a preset `.grad`, db) against the fp32 composition and
//! against the same layer with plain rows. The CPU tests (src/runtime/linear_grad.rs) check the values exactly
//! in fp64; this one checks the padded GEMMs and their kernels on the card, and the bias
//! gradients' column-sum kernel.
//!
//! Needs a CUDA device and a build with the kernels; elsewhere (CI) each test prints why it
//! skipped and passes.

mod common;

use common::{kernel_gpu, serial};
use pwm::runtime::linear_grad;
use tch::{Device, Kind, Tensor};

/// The GPU the kernel tests run on, when this build has both it and the linear_grad shim
/// (otherwise the test says why it skips).
fn shim_gpu() -> Option<Device> {
    let device = kernel_gpu()?;
    if !linear_grad::compiled() {
        eprintln!("skipped: this build has no linear_grad shim");
        return None;
    }
    Some(device)
}

/// The largest error of `got` against `want` over the largest |want|.
fn relative(got: &Tensor, want: &Tensor) -> f64 {
    let got = got.to_kind(Kind::Float);
    (&got - want).abs().max().double_value(&[]) / want.abs().max().double_value(&[]).max(1e-12)
}

/// Output, dx, dW (added into a `.grad` preset to `preset`) and db of `sum(y * r)` through the
/// shim with rows `align` elements apart.
fn run(align: i64, x: &Tensor, w: &Tensor, b: &Tensor, r: &Tensor, preset: f64) -> (Tensor, Tensor, Tensor, Tensor) {
    let x = x.detach().set_requires_grad(true);
    let w = w.detach().set_requires_grad(true);
    let b = b.detach().set_requires_grad(true);
    let flat = Tensor::full([w.numel() as i64 + 8], preset, (w.kind(), w.device()));
    pwm::runtime::grad_hooks::set_grad(&w, &flat.narrow(0, 8, w.numel() as i64).view_as(&w)).unwrap();
    let y = linear_grad::linear_with_row_alignment(&x, &w, Some(&b), align).unwrap();
    (&y * r).sum(Kind::Float).backward();
    (y.detach(), x.grad(), w.grad(), b.grad())
}

#[test]
fn padded_output_rows_on_the_gpu_match_the_fp32_composition() {
    let _serial = serial();
    let Some(device) = shim_gpu() else { return };
    let bf = (Kind::BFloat16, device);
    // (batch, rows, in, out): the LM head's width and a small odd one.
    for (i, &(bsz, rows, k, n)) in [(2, 300, 512, 4001), (1, 1024, 2048, 66690)].iter().enumerate() {
        tch::manual_seed(90 + i as i64);
        let x = Tensor::randn([bsz, rows, k], bf);
        let w = (Tensor::randn([n, k], (Kind::Float, device)) * 0.03).to_kind(Kind::BFloat16);
        let b = (Tensor::randn([n], (Kind::Float, device)) * 0.1).to_kind(Kind::BFloat16);
        let r = Tensor::randn([bsz, rows, n], bf);
        let (y, dx, dw, db) = run(8, &x, &w, &b, &r, 0.5);
        let padded = (n + 7) / 8 * 8;
        assert_eq!((y.size(), y.stride()), (vec![bsz, rows, n], vec![rows * padded, padded, 1]), "case {i}: rows in a padded stride");
        // The fp32 composition of the same bf16 values.
        let f = |t: &Tensor| t.to_kind(Kind::Float);
        let y32 = f(&x).linear(&f(&w), Some(&f(&b)));
        let r2 = f(&r).view([-1, n]);
        let dx32 = r2.mm(&f(&w)).view([bsz, rows, k]);
        let dw32 = r2.tr().mm(&f(&x).view([-1, k])) + 0.5;
        let db32 = r2.sum_dim_intlist(0, false, Kind::Float) + 0.5;
        let errs = [relative(&y, &y32), relative(&dx, &dx32), relative(&dw, &dw32), relative(&db, &db32)];
        // The same layer with plain rows (cuBLAS's align-2 kernels): the same bound.
        let (py, pdx, pdw, _) = run(1, &x, &w, &b, &r, 0.5);
        assert!(py.is_contiguous());
        let plain = [relative(&py, &y32), relative(&pdx, &dx32), relative(&pdw, &dw32)];
        let show = |v: &[f64]| v.iter().map(|e| format!("{e:.2e}")).collect::<Vec<_>>().join(" / ");
        eprintln!("case {i} ({bsz}x{rows} x {k} -> {n}): y / dx / dW / db {} from fp32; plain rows {}", show(&errs), show(&plain));
        // One bf16 rounding of each result (2^-9 of the largest) plus the sums' order; db, a
        // column sum of up to 2048 values, gets twice that.
        for ((what, e), bound) in ["y", "dx", "dW", "db"].iter().zip(errs).zip([8e-3, 8e-3, 8e-3, 1.6e-2]) {
            assert!(e < bound, "case {i}: {what} is {e:e} from the fp32 composition (bound {bound:e})");
        }
        assert_eq!(dw.device(), Device::Cuda(0));
    }
}

/// The bias gradients' column sums (csrc/column_sum.cu) on the card: added into a preset bias
/// `.grad` in place (counted) or written fresh, for a linear layer and for the four layers of a
/// shared-input node, against the fp32 sums; and libtorch's reduction with the kernel switched
/// off (`PWM_BIAS_COLUMN_SUM=0`), which the counter must not see.
#[test]
fn bias_gradients_take_the_column_sum_kernel_and_match_the_fp32_sums() {
    let _serial = serial();
    let Some(device) = shim_gpu() else { return };
    let bf = (Kind::BFloat16, device);
    let preset_grad = |b: &Tensor, value: f64| {
        let flat = Tensor::full([b.numel() as i64 + 8], value, (Kind::BFloat16, device));
        pwm::runtime::grad_hooks::set_grad(b, &flat.narrow(0, 8, b.numel() as i64)).unwrap();
    };
    // (rows, in, out, preset .grad, kernel on): the paper's widths, a few rows, the switch off.
    let cases = [(1400, 256, 2048, Some(0.25), true), (333, 128, 8192, None, true), (5, 64, 64, Some(-1.0), true), (700, 64, 2048, Some(0.5), false)];
    for (i, &(rows, k, n, preset, kernel)) in cases.iter().enumerate() {
        tch::manual_seed(120 + i as i64);
        let x = Tensor::randn([rows, k], bf).set_requires_grad(true);
        let w = ((Tensor::randn([n, k], (Kind::Float, device)) * 0.05).to_kind(Kind::BFloat16)).set_requires_grad(true);
        let b = Tensor::zeros([n], bf).set_requires_grad(true);
        let r = Tensor::randn([rows, n], bf);
        if let Some(v) = preset {
            preset_grad(&b, v);
        }
        std::env::set_var("PWM_BIAS_COLUMN_SUM", if kernel { "1" } else { "0" });
        let before = linear_grad::bias_sums_in_place();
        let y = linear_grad::linear_with_row_alignment(&x, &w, Some(&b), 1).unwrap();
        (&y * &r).sum(Kind::Float).backward();
        let in_place = linear_grad::bias_sums_in_place() - before;
        std::env::remove_var("PWM_BIAS_COLUMN_SUM");
        let db32 = r.to_kind(Kind::Float).sum_dim_intlist(0, false, Kind::Float) + preset.unwrap_or(0.0);
        let err = relative(&b.grad(), &db32);
        eprintln!("case {i} ({rows} x {k} -> {n}, preset {preset:?}, kernel {kernel}): db {err:.2e} from fp32, {in_place} in place");
        assert!(err < 1.6e-2, "case {i}: db is {err:e} from the fp32 sums");
        let want = i64::from(kernel && preset.is_some());
        assert_eq!(in_place, want, "case {i}: bias sums added in place");
    }
    // A shared-input node: q, k, v and fc1's four biases, each with a preset `.grad`.
    tch::manual_seed(130);
    let (rows, k, widths) = (600, 128, [128, 128, 128, 512]);
    let x = Tensor::randn([rows, k], bf).set_requires_grad(true);
    let layers: Vec<(Tensor, Tensor)> = widths
        .iter()
        .map(|&n| (((Tensor::randn([n, k], (Kind::Float, device)) * 0.05).to_kind(Kind::BFloat16)).set_requires_grad(true), Tensor::zeros([n], bf).set_requires_grad(true)))
        .collect();
    for (_, b) in &layers {
        preset_grad(b, 0.125);
    }
    let before = linear_grad::bias_sums_in_place();
    let ys = linear_grad::shared_input(&x, [0, 1, 2, 3].map(|j| (&layers[j].0, &layers[j].1)), None).unwrap();
    let rs: Vec<Tensor> = widths.iter().map(|&n| Tensor::randn([rows, n], bf)).collect();
    let loss = ys.iter().zip(&rs).map(|(y, r)| (y * r).sum(Kind::Float)).fold(Tensor::zeros([], (Kind::Float, device)), |a, l| a + l);
    loss.backward();
    assert_eq!(linear_grad::bias_sums_in_place() - before, 4, "the shared-input node's four bias sums in place");
    for (j, ((_, b), r)) in layers.iter().zip(&rs).enumerate() {
        let err = relative(&b.grad(), &(r.to_kind(Kind::Float).sum_dim_intlist(0, false, Kind::Float) + 0.125));
        assert!(err < 1.6e-2, "shared-input layer {j}: db is {err:e} from the fp32 sums");
    }
}

/// The shared-input node with the MLP inside on the card: q, k, v and the MLP
/// fc2(gelu_tanh(fc1(x))) against the fp32 composition, with the GELU and its derivative in
/// cuBLASLt's GEMM epilogues (csrc/gelu_gemm.cpp; two epilogue GEMMs counted a forward and
/// backward) and, with `PWM_GELU_EPILOGUE=0`, as libtorch's kernels (none counted). fc1's and
/// fc2's weights accumulate into preset `.grad`s, as in training.
#[test]
fn the_mlp_inside_the_shared_input_node_matches_the_fp32_composition() {
    let _serial = serial();
    let Some(device) = shim_gpu() else { return };
    let bf = (Kind::BFloat16, device);
    let (d, f) = (256, 1024);
    // (batch, rows, epilogue on, fc1's bias gradient in it too): an even count (the default
    // switches), an odd one with PWM_GELU_BGRAD=1, and the epilogues off.
    for (i, &(bsz, rows, epilogue, bgrad_on)) in [(2, 500, true, false), (1, 333, true, true), (2, 500, false, false)].iter().enumerate() {
        tch::manual_seed(140 + i as i64);
        let weight = |n: i64, k: i64| (Tensor::randn([n, k], (Kind::Float, device)) * (1.0 / (k as f64).sqrt())).to_kind(Kind::BFloat16);
        let bias = |n: i64| (Tensor::randn([n], (Kind::Float, device)) * 0.5).to_kind(Kind::BFloat16);
        let x = Tensor::randn([bsz, rows, d], bf);
        // q, k, v (d wide each), fc1 (d → f), fc2 (f → d).
        let params: Vec<(Tensor, Tensor)> = [(d, d), (d, d), (d, d), (f, d), (d, f)].iter().map(|&(n, k)| (weight(n, k), bias(n))).collect();
        let rs: Vec<Tensor> = (0..4).map(|_| Tensor::randn([bsz, rows, d], bf)).collect();
        // Through the node.
        let xg = x.detach().set_requires_grad(true);
        let ps: Vec<(Tensor, Tensor)> = params.iter().map(|(w, b)| (w.detach().set_requires_grad(true), b.detach().set_requires_grad(true))).collect();
        for (w, _) in &ps[3..] {
            let flat = Tensor::full([w.numel() as i64 + 8], 0.25, bf);
            pwm::runtime::grad_hooks::set_grad(w, &flat.narrow(0, 8, w.numel() as i64).view_as(w)).unwrap();
        }
        std::env::set_var("PWM_GELU_EPILOGUE", if epilogue { "1" } else { "0" });
        std::env::set_var("PWM_GELU_BGRAD", if bgrad_on { "1" } else { "0" });
        let (before, bgrad_before) = (pwm::runtime::gelu_gemm::epilogue_gemms(), pwm::runtime::gelu_gemm::bgrad_gemms());
        let ys = linear_grad::shared_input(&xg, [0, 1, 2, 3].map(|j| (&ps[j].0, &ps[j].1)), Some((&ps[4].0, &ps[4].1))).unwrap();
        ys.iter().zip(&rs).map(|(y, r)| (y * r).sum(Kind::Float)).fold(Tensor::zeros([], (Kind::Float, device)), |a, l| a + l).backward();
        let fused = pwm::runtime::gelu_gemm::epilogue_gemms() - before;
        // fc1's bias gradient in the backward's epilogue (PWM_GELU_BGRAD=1) where cuBLASLt
        // offers it; db fc1's bound below holds either way.
        let bgrad = pwm::runtime::gelu_gemm::bgrad_gemms() - bgrad_before;
        std::env::remove_var("PWM_GELU_EPILOGUE");
        std::env::remove_var("PWM_GELU_BGRAD");
        // The fp32 composition of the same bf16 values.
        let x32 = x.to_kind(Kind::Float).set_requires_grad(true);
        let p32: Vec<(Tensor, Tensor)> = params.iter().map(|(w, b)| (w.to_kind(Kind::Float).set_requires_grad(true), b.to_kind(Kind::Float).set_requires_grad(true))).collect();
        let mut want: Vec<Tensor> = p32[..3].iter().map(|(w, b)| x32.linear(w, Some(b))).collect();
        want.push(x32.linear(&p32[3].0, Some(&p32[3].1)).gelu("tanh").linear(&p32[4].0, Some(&p32[4].1)));
        want.iter().zip(&rs).map(|(y, r)| (y * r.to_kind(Kind::Float)).sum(Kind::Float)).fold(Tensor::zeros([], (Kind::Float, device)), |a, l| a + l).backward();
        let mut errs = vec![("mlp output", relative(&ys[3], &want[3])), ("q", relative(&ys[0], &want[0])), ("dx", relative(&xg.grad(), &x32.grad()))];
        for (j, name) in ["fc1", "fc2"].iter().enumerate() {
            let (w, b) = (&ps[3 + j], &p32[3 + j]);
            errs.push((if j == 0 { "dW fc1" } else { "dW fc2" }, relative(&(w.0.grad().to_kind(Kind::Float) - 0.25), &b.0.grad())));
            errs.push((if j == 0 { "db fc1" } else { "db fc2" }, relative(&w.1.grad(), &b.1.grad())));
            assert_eq!(w.0.grad().device(), device, "{name}");
        }
        eprintln!("case {i} ({bsz}x{rows}, epilogue {epilogue}): {fused} epilogue GEMMs ({bgrad} forming fc1's bias gradient); {}", errs.iter().map(|(n, e)| format!("{n} {e:.2e}")).collect::<Vec<_>>().join(", "));
        // A few bf16 roundings of each result; the bias sums over up to 1000 rows get twice that.
        for (name, e) in &errs {
            let bound = if name.starts_with("db") { 2e-2 } else { 1.2e-2 };
            assert!(*e < bound, "case {i}: {name} is {e:e} from the fp32 composition (bound {bound:e})");
        }
        let want_fused = if epilogue && pwm::runtime::gelu_gemm::compiled() { 2 } else { 0 };
        assert_eq!(fused, want_fused, "case {i}: GEMMs with a GELU epilogue");
        assert!(bgrad <= i64::from(epilogue && bgrad_on), "case {i}: {bgrad} bias-gradient epilogues");
    }
}
