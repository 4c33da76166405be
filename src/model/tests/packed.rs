//! Inference packing (`model::packing`, `Phi::pack_for_inference`) on a whole model: the same
//! outputs as separate projections, on every path that reads the packed columns.

use super::*;

#[test]
fn packed_block_inputs_give_the_same_model_and_refuse_a_flat_buffer() {
    let (vs, m) = tiny_model(4);
    let ids = Tensor::randint(50, [2, 6], (Kind::Int64, Device::Cpu));
    let before = m.forward(&ids, None).unwrap();
    assert!(!m.qkv_packed() && !m.inputs_packed() && !m.outputs_packed(), "separately allocated projections are not back to back");
    m.pack_for_inference().unwrap();
    assert!(m.qkv_packed() && m.inputs_packed() && m.outputs_packed());
    m.pack_for_inference().unwrap(); // idempotent
    // The VarStore's own variables moved too (checkpoints, loaders and the heads see them):
    // k after q, fc1 after v.
    let vars = vs.variables();
    let (q, k) = (&vars["model.layers.1.self_attn.q_proj.weight"], &vars["model.layers.1.self_attn.k_proj.weight"]);
    assert_eq!(k.data_ptr() as usize, q.data_ptr() as usize + (q.numel() * 4));
    let (v, fc1) = (&vars["model.layers.1.self_attn.v_proj.weight"], &vars["model.layers.1.mlp.fc1.weight"]);
    assert_eq!(fc1.data_ptr() as usize, v.data_ptr() as usize + (v.numel() * 4));
    // fc2's columns start where dense's first row ends; rows D + F apart in both.
    let (dense, fc2) = (&vars["model.layers.1.self_attn.dense.weight"], &vars["model.layers.1.mlp.fc2.weight"]);
    let (d, f) = (tiny_cfg().hidden_size, tiny_cfg().intermediate_size);
    assert_eq!(fc2.data_ptr() as usize, dense.data_ptr() as usize + (d as usize * 4));
    assert_eq!((dense.stride(), fc2.stride()), (vec![d + f, 1], vec![d + f, 1]));
    // Inference (no gradient recorded) takes the one q|k|v|fc1 GEMM; with autograd on, the
    // separate GEMMs run (the variables require gradients).
    let gemms = |qkv, inputs, outputs| PackedGemms { qkv, inputs, outputs };
    assert_eq!(tch::no_grad(|| m.runs_packed_gemms()), gemms(true, true, true), "a packed model must run the packed GEMMs under no_grad");
    assert_eq!(m.runs_packed_gemms(), gemms(false, false, false));
    let packed = tch::no_grad(|| m.forward(&ids, None)).unwrap();
    assert!(max_rel(&packed, &before) < 1e-5, "one q|k|v|fc1 GEMM and one dense|fc2 GEMM must compute the six projections");
    // q|k|v packed with fc1 apart (the attention's own one GEMM) computes the same model.
    let (vs3, m3) = tiny_model(4);
    let vars3 = vs3.variables();
    for layer in 0..tiny_cfg().num_layers {
        let names = ["q_proj", "k_proj", "v_proj"].map(|n| format!("model.layers.{layer}.self_attn.{n}.weight"));
        let parts = names.each_ref().map(|n| &vars3[n.as_str()]);
        crate::model::packing::stack_in_one_buffer(&parts, &["q", "k", "v"], "test").unwrap();
        let names = ["q_proj", "k_proj", "v_proj"].map(|n| format!("model.layers.{layer}.self_attn.{n}.bias"));
        let parts = names.each_ref().map(|n| &vars3[n.as_str()]);
        crate::model::packing::stack_in_one_buffer(&parts, &["q", "k", "v"], "test").unwrap();
    }
    assert!(m3.qkv_packed() && !m3.inputs_packed() && !m3.outputs_packed());
    assert_eq!(tch::no_grad(|| m3.runs_packed_gemms()), gemms(true, false, false));
    let qkv_only = tch::no_grad(|| m3.forward(&ids, None)).unwrap();
    assert!(max_rel(&qkv_only, &before) < 1e-5, "one q|k|v GEMM must compute the three projections");
    // With autograd on the separate GEMMs run, so every projection gets its own gradient.
    let (k0, fc1_0) = (&vars["model.layers.0.self_attn.k_proj.weight"], &vars["model.layers.0.mlp.fc1.bias"]);
    let (dense0, fc2_0) = (&vars["model.layers.0.self_attn.dense.weight"], &vars["model.layers.0.mlp.fc2.weight"]);
    let loss = m.forward(&ids, None).unwrap().square().sum(Kind::Float);
    let g = Tensor::run_backward(&[&loss], &[k0, fc1_0, dense0, fc2_0], false, false);
    for (name, g) in ["k_proj.weight", "fc1.bias", "dense.weight", "fc2.weight"].iter().zip(&g) {
        assert!(g.abs().sum(Kind::Float).double_value(&[]) > 0.0, "{name} must get a gradient");
    }
    // Cached steps (a prefill, then a fixed-shape step) read the packed columns the same way.
    let (_vs4, plain) = tiny_model(4);
    let cached_step = |model: &Phi| -> Tensor {
        let mut c = KvCache::new(model.config(), 2, 12, Kind::Float, Device::Cpu).unwrap();
        tch::no_grad(|| {
            let _ = model.forward_embeds(&model.embed(&ids).unwrap(), None, None, Some(&mut c)).unwrap();
            c.sync_len_tensor().unwrap();
            model.forward_fixed(&model.embed(&ids.narrow(1, 0, 2)).unwrap(), &mut c, ChunkAttention::Bidirectional).unwrap()
        })
    };
    assert!(max_rel(&cached_step(&m), &cached_step(&plain)) < 1e-5, "packed cached steps");
    // Writing the packed buffer through a variable changes the model (no stale copy).
    tch::no_grad(|| {
        let _ = fc1.shallow_clone().fill_(0.0);
    });
    assert!(max_rel(&tch::no_grad(|| m.forward(&ids, None)).unwrap(), &before) > 1e-4);

    // Variables inside a larger buffer (an optimizer's flat buffer) are left alone, with a reason.
    let (vs2, m2) = tiny_model(5);
    let vars = vs2.variables();
    let total: i64 = vars.values().map(|t| t.numel() as i64).sum();
    let flat = Tensor::zeros([total], (Kind::Float, Device::Cpu));
    let mut off = 0;
    tch::no_grad(|| {
        for v in vars.values() {
            let mut v = v.shallow_clone();
            let k = v.numel() as i64;
            let mut view = flat.narrow(0, off, k).view(v.size().as_slice());
            view.copy_(&v);
            v.set_data(&view);
            off += k;
        }
    });
    let err = format!("{:#}", m2.pack_for_inference().unwrap_err());
    assert!(err.contains("flat buffer") && err.contains("decoder layer 0"), "{err}");
    assert!(!m2.qkv_packed());
}
