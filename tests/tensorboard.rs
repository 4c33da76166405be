//! pwm's TensorBoard files, read back by TensorBoard's own Python reader.

mod common;
use common::*;

#[test]
fn tensorboard_reads_scalars_and_non_square_images() {
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny_engine_config(d.path(), 5, 0, "");
    let run = d.path().join("run");
    let o = run_pwm(&["train", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    // A 3-wide, 2-high image: a writer that swaps width and height fails this.
    let mut w = pwm::observe::tensorboard::EventWriter::create(&run.join("tb")).unwrap();
    let rgb: Vec<u8> = (0..18).map(|i| i as u8 * 10).collect();
    w.image_rgb("frames/test", 7, 3, 2, &rgb).unwrap();
    drop(w);

    let out = run_python("tensorboard_read.py", &[run.join("tb").to_str().unwrap()]);
    let v: serde_json::Value = serde_json::from_str(out.trim().lines().last().unwrap()).unwrap();
    let tb_loss: Vec<(u64, f64)> = v["scalars"]["train/loss"].as_array().unwrap().iter().map(|e| (e[0].as_u64().unwrap(), e[1].as_f64().unwrap())).collect();
    let jsonl = losses(&run);
    assert_eq!(tb_loss.len(), jsonl.len());
    for ((s1, a), (s2, b)) in tb_loss.iter().zip(&jsonl) {
        assert_eq!(s1, s2);
        assert!((a - b).abs() <= 1e-6 * b.abs(), "{a} vs {b}");
    }
    assert_eq!(v["images"]["frames/test"][0], serde_json::json!([7, 3, 2]));
    assert!(v["scalars"]["train/lr"].as_array().unwrap().len() == 5);
}
