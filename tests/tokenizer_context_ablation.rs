//! "Context helps": two tiny tokenizers trained identically, one reading the Q_h features of the
//! context frames and one with those features zeroed (`forward_train(.., zero_context = true)`),
//! on future frames that are half-resolution copies of the sample's context scene. Q_l's 8 codes
//! of 6 bits cannot carry a 16×32 image of 4×8 random smooth blocks, the context can, so the
//! branch with context must reconstruct held-out frames with a clearly higher PSNR.
//!
//! Findings behind the settings: with zero-initialised cross-attention position embeddings
//! (the public PWM init, `context_pos_init = "zeros"`) no gain appeared within 2000 steps; the
//! tiny config's `"sincos"` init gave +1.07 dB (15.35 vs 14.28) after 1000 steps. Takes about
//! 2.5 minutes on two busy cores, hence `#[ignore]`:
//! `cargo test --release --test tokenizer_context_ablation -- --ignored`.
use pwm::image_tokenizer::{psnr, ContextTokenizer, TokenizerConfig};
use tch::nn::OptimizerConfig;
use tch::{nn, Device, Kind, Tensor};

/// S scenes of smooth random images in [−1, 1] (4×8 noise upsampled to 32×64), each seen by both
/// context frames; the two futures of a sample are the scene at half resolution.
fn batch(s: i64) -> (Tensor, Tensor) {
    let scene = (Tensor::rand([s, 3, 4, 8], (Kind::Float, Device::Cpu)) * 2 - 1).upsample_bilinear2d([32, 64], false, None, None);
    let ctx = scene.repeat_interleave_self_int(2, 0, None);
    let fut = ctx.avg_pool2d([2, 2], [2, 2], [0, 0], false, true, None::<i64>);
    (ctx, fut)
}

fn train_and_eval(zero_context: bool, steps: usize) -> f64 {
    tch::manual_seed(7);
    let tok = ContextTokenizer::new(&TokenizerConfig::tiny(), Device::Cpu).unwrap();
    let mut opt = nn::Adam::default().build(&tok.low_vs, 3e-3).unwrap();
    for _ in 0..steps {
        let (ctx, fut) = batch(4);
        let out = tok.forward_train(&ctx, &fut, true, zero_context).unwrap();
        let loss = (&out.recon_BCHW - &fut).abs().mean(Kind::Float) + &out.low.commit_loss + &out.low.entropy_loss;
        opt.backward_step(&loss);
    }
    tch::manual_seed(1234);
    let (ctx, fut) = batch(8);
    let out = tch::no_grad(|| tok.forward_train(&ctx, &fut, false, zero_context)).unwrap();
    psnr(&out.recon_BCHW.clamp(-1.0, 1.0), &fut, 2.0).unwrap()
}

#[test]
#[ignore = "trains two tiny tokenizers for 1000 steps (about 2.5 minutes on 2 cores)"]
fn context_features_improve_reconstruction() {
    tch::set_num_threads(1); // deterministic and steadier on a shared 2-core machine
    let t0 = std::time::Instant::now();
    let with = train_and_eval(false, 1000);
    let without = train_and_eval(true, 1000);
    eprintln!("PSNR with context {with:.2} dB, zeroed context {without:.2} dB ({:.1} s)", t0.elapsed().as_secs_f64());
    assert!(with > without + 0.5, "context did not help: {with:.2} vs {without:.2} dB");
}
