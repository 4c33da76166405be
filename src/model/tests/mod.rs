//! Unit tests of the transformer that need a whole (tiny) model.

use super::*;
use crate::io::safetensors as st;
use crate::sequence::mask::{block_mask, AttnSpec};
use tch::{nn::VarStore, Device, Kind, Tensor};

mod packed;
mod prefill;

fn tiny_cfg() -> PhiConfig {
    crate::test_support::tiny_phi_config(50, 32, 4, 64)
}

/// Deterministic whatever the other test threads draw; std 0.2 (not 0.02) so that attention
/// patterns matter in the comparisons below.
fn tiny_model(seed: i64) -> (VarStore, Phi) {
    crate::test_support::seeded_phi(&tiny_cfg(), seed as u64, 0.2)
}

fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
    let diff = (a - b).abs().max().double_value(&[]);
    diff / b.abs().max().double_value(&[]).max(1e-12)
}

#[test]
fn variable_names_are_hf_keys() {
    let (vs, _) = tiny_model(0);
    let mut names: Vec<String> = vs.variables().into_keys().collect();
    names.sort();
    let mut want = vec![
        "lm_head.bias".to_string(),
        "lm_head.weight".into(),
        "model.embed_tokens.weight".into(),
        "model.final_layernorm.bias".into(),
        "model.final_layernorm.weight".into(),
    ];
    for i in 0..2 {
        for s in ["input_layernorm", "mlp.fc1", "mlp.fc2", "self_attn.dense", "self_attn.k_layernorm", "self_attn.k_proj", "self_attn.q_layernorm", "self_attn.q_proj", "self_attn.v_proj"] {
            want.push(format!("model.layers.{i}.{s}.weight"));
            want.push(format!("model.layers.{i}.{s}.bias"));
        }
    }
    want.sort();
    assert_eq!(names, want);
    assert_eq!(vs.trainable_variables().len(), want.len());
}

#[test]
fn none_mask_equals_explicit_causal_mask() {
    let (_vs, m) = tiny_model(1);
    let ids = Tensor::randint(50, [2, 7], (Kind::Int64, Device::Cpu));
    let mut s = AttnSpec::new();
    s.push_causal(7);
    let mask = block_mask(&[&s, &s], 7, Device::Cpu).unwrap();
    let a = m.forward(&ids, None).unwrap();
    let b = m.forward(&ids, Some(&mask)).unwrap();
    assert!(max_rel(&a, &b) < 1e-6);
    // Causality: changing the last token leaves earlier logits untouched.
    let ids2 = ids.copy();
    let _ = ids2.get(0).get(6).fill_(3);
    let c = m.forward(&ids2, None).unwrap();
    assert!(max_rel(&a.narrow(1, 0, 6), &c.narrow(1, 0, 6)) < 1e-6);
}

#[test]
fn kv_cache_chunks_match_full_forward_with_block_mask() {
    let (_vs, m) = tiny_model(2);
    // Layout: 3 causal text tokens, then three 5-token frames (bidirectional each), then 2 causal.
    let chunks: [(i64, ChunkAttention); 6] = [
        (3, ChunkAttention::Causal),
        (5, ChunkAttention::Bidirectional),
        (5, ChunkAttention::Bidirectional),
        (5, ChunkAttention::Bidirectional),
        (1, ChunkAttention::Causal),
        (1, ChunkAttention::Causal),
    ];
    let mut spec = AttnSpec::new();
    for (n, kind) in chunks {
        match kind {
            ChunkAttention::Causal => spec.push_causal(n as usize),
            ChunkAttention::Bidirectional => spec.push_block(n as usize),
        }
    }
    let l = spec.len() as i64;
    let ids = Tensor::randint(50, [2, l], (Kind::Int64, Device::Cpu));
    let mask = block_mask(&[&spec, &spec], l as usize, Device::Cpu).unwrap();
    let full = tch::no_grad(|| m.forward(&ids, Some(&mask))).unwrap();
    let mut cache = KvCache::new(m.config(), 2, 32, Kind::Float, Device::Cpu).unwrap();
    let mut outs = Vec::new();
    let mut off = 0;
    tch::no_grad(|| {
        for (n, kind) in chunks {
            let x = m.embed(&ids.narrow(1, off, n)).unwrap();
            let h = m.forward_chunk(&x, &mut cache, kind, None).unwrap();
            outs.push(m.lm_head(&h).unwrap());
            off += n;
        }
    });
    assert_eq!(cache.len(), l);
    let cached = Tensor::cat(&outs, 1);
    let err = max_rel(&cached, &full);
    assert!(err < 1e-5, "cached vs full max rel err {err}");
    // A cached causal step without a mask equals the causal chunk.
    let x = m.embed(&ids.narrow(1, 0, 4)).unwrap();
    let mut c2 = KvCache::new(m.config(), 2, 5, Kind::Float, Device::Cpu).unwrap();
    let h_a = tch::no_grad(|| m.forward_embeds(&x.narrow(1, 0, 2), None, None, Some(&mut c2)).and_then(|_| m.forward_embeds(&x.narrow(1, 2, 2), None, None, Some(&mut c2)))).unwrap();
    let h_b = tch::no_grad(|| m.forward_embeds(&x, None, None, None)).unwrap();
    assert!(max_rel(&h_a, &h_b.narrow(1, 2, 2)) < 1e-5);
    assert!(m.forward_embeds(&x, None, None, Some(&mut c2)).is_err(), "cache is full");
}

#[test]
fn set_data_repointing_is_seen_by_the_model() {
    // The engine re-points variables into a flat buffer with set_data; the model must follow.
    let (vs, m) = tiny_model(3);
    let ids = Tensor::randint(50, [1, 5], (Kind::Int64, Device::Cpu));
    let before = m.forward(&ids, None).unwrap();
    let vars = vs.variables();
    let total: i64 = vars.values().map(|t| t.numel() as i64).sum();
    let flat = Tensor::zeros([total], (Kind::Float, Device::Cpu));
    let mut off = 0;
    tch::no_grad(|| {
        let mut names: Vec<_> = vars.keys().collect();
        names.sort();
        for n in names {
            let mut v = vars[n].shallow_clone();
            let k = v.numel() as i64;
            let mut view = flat.narrow(0, off, k).view(v.size().as_slice());
            view.copy_(&v);
            v.set_data(&view);
            off += k;
        }
    });
    let same = m.forward(&ids, None).unwrap();
    assert!(max_rel(&same, &before) < 1e-7);
    tch::no_grad(|| {
        let _ = flat.narrow(0, 0, 10).fill_(0.5);
    });
    let names_first = { let mut n: Vec<_> = vars.keys().cloned().collect(); n.sort(); n[0].clone() };
    assert_eq!(names_first, "lm_head.bias");
    let after = m.forward(&ids, None).unwrap();
    assert!(max_rel(&after, &before) > 1e-4, "writing the flat buffer must change the model");
}

#[test]
fn replaced_embeddings_and_hidden_states() {
    let (_vs, m) = tiny_model(4);
    let ids = Tensor::randint(50, [1, 6], (Kind::Int64, Device::Cpu));
    let x = m.embed(&ids).unwrap();
    let slot = Tensor::randn([1, 1, 32], (Kind::Float, Device::Cpu));
    let x2 = Tensor::cat(&[x.narrow(1, 0, 3), slot, x.narrow(1, 4, 2)], 1);
    let h1 = m.forward_embeds(&x, None, None, None).unwrap();
    let h2 = m.forward_embeds(&x2, None, None, None).unwrap();
    assert!(max_rel(&h1.narrow(1, 0, 3), &h2.narrow(1, 0, 3)) < 1e-6);
    assert!(max_rel(&h1.narrow(1, 3, 3), &h2.narrow(1, 3, 3)) > 1e-4);
    let picked = h2.index_select(1, &Tensor::from_slice(&[3i64, 5]));
    assert_eq!(picked.size(), vec![1, 2, 32]);

    // The helpers: per-sample positions, gradients reach the replacement values.
    let x_b = m.embed(&Tensor::randint(50, [2, 6], (Kind::Int64, Device::Cpu))).unwrap();
    let pos = Tensor::from_slice(&[1i64, 4, 0, 5]).view([2, 2]);
    let vals = Tensor::randn([2, 2, 32], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let y = replace_positions(&x_b, &pos, &vals).unwrap();
    assert!(y.get(0).get(4).equal(&vals.get(0).get(1)) && y.get(1).get(0).equal(&vals.get(1).get(0)));
    assert!(y.get(0).get(0).equal(&x_b.get(0).get(0)));
    let h = m.forward_embeds(&y, None, None, None).unwrap();
    let g = gather_positions(&h, &pos).unwrap();
    assert!(g.get(1).get(1).equal(&h.get(1).get(5)));
    g.sum(Kind::Float).backward();
    assert!(vals.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0);
    assert!(replace_positions(&x_b, &pos, &vals.narrow(1, 0, 1)).is_err());
}

#[test]
fn bf16_parameters_run_close_to_fp32() {
    let (mut vs, m) = tiny_model(5);
    let ids = Tensor::randint(50, [2, 6], (Kind::Int64, Device::Cpu));
    let f = m.forward(&ids, None).unwrap();
    vs.bfloat16();
    let b = m.forward(&ids, None).unwrap();
    assert_eq!(b.kind(), Kind::BFloat16);
    let err = max_rel(&b.to_kind(Kind::Float), &f);
    assert!(err < 5e-2, "bf16 vs fp32 {err}");
}

#[test]
fn save_load_round_trip_resize_and_errors() {
    let (vs, m) = tiny_model(6);
    // A module sharing the VarStore outside model.* / lm_head.* is neither saved nor required.
    let _head = vs.root().sub("action_head").zeros("weight", &[2, 2]);
    let dir = tempfile::tempdir().unwrap();
    save_hf(dir.path(), m.config(), &vs).unwrap();
    let loaded = load_phi(dir.path(), &LoadOptions::default()).unwrap();
    assert_eq!(loaded.layout, CheckpointLayout::HuggingFace);
    assert_eq!(&loaded.config, m.config());
    let ids = Tensor::randint(50, [1, 5], (Kind::Int64, Device::Cpu));
    let a = m.forward(&ids, None).unwrap();
    let b = loaded.model.forward(&ids, None).unwrap();
    assert!(a.equal(&b), "exact round trip");

    // Vocabulary growth: a layout whose base is 50 rows (text 20 + pad + 9 + ctx 19 + mask).
    let layout = crate::vocab::VocabLayout::new(&crate::vocab::VocabConfig {
        text_vocab_size: 20, sot_eot_id: 19, num_specials: 9, context_codebook_size: 19, dynamic_codebook_size: 7, showo_compat_ids: false,
    }).unwrap();
    assert_eq!(layout.base_total(), 50);
    let opts = LoadOptions { vocab: Some(layout), ..LoadOptions::default() };
    let grown = load_phi(dir.path(), &opts).unwrap();
    assert_eq!(grown.config.vocab_size, 57);
    let e = grown.vs.variables()["model.embed_tokens.weight"].shallow_clone();
    assert!(e.narrow(0, 50, 7).equal(&e.narrow(0, 30, 7)), "new rows copy the context rows");
    let lb = grown.vs.variables()["lm_head.bias"].shallow_clone();
    assert!(lb.narrow(0, 0, 50).equal(&vs.variables()["lm_head.bias"]));
    // Logits of the old ids are unchanged by the growth.
    let g = grown.model.forward(&ids, None).unwrap();
    assert!(g.narrow(2, 0, 50).allclose(&a, 1e-6, 1e-6, false));

    // Missing key and wrong shape give errors naming file and key.
    let bad = tempfile::tempdir().unwrap();
    let mut t: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(k, _)| k != "model.layers.1.mlp.fc2.bias").collect();
    std::fs::copy(dir.path().join("config.json"), bad.path().join("config.json")).unwrap();
    st::save(&bad.path().join("model.safetensors"), &t, None).unwrap();
    let err = format!("{:#}", load_phi(bad.path(), &LoadOptions::default()).err().unwrap());
    assert!(err.contains("model.layers.1.mlp.fc2.bias") && err.contains("model.safetensors"), "{err}");
    t.push(("model.layers.1.mlp.fc2.bias".into(), Tensor::zeros([3], (Kind::Float, Device::Cpu))));
    st::save(&bad.path().join("model.safetensors"), &t, None).unwrap();
    let err = format!("{:#}", load_phi(bad.path(), &LoadOptions::default()).err().unwrap());
    assert!(err.contains("model.layers.1.mlp.fc2.bias") && err.contains("[3]"), "{err}");
    let err = format!("{:#}", load_phi(&bad.path().join("nope"), &LoadOptions::default()).err().unwrap());
    assert!(err.contains("nope"), "{err}");
}

#[test]
fn sharded_hf_directory_loads() {
    let (vs, m) = tiny_model(7);
    let dir = tempfile::tempdir().unwrap();
    save_hf(dir.path(), m.config(), &vs).unwrap();
    // Split model.safetensors into two shards plus an index, as large HF checkpoints are stored.
    let all = st::load_all(&dir.path().join("model.safetensors")).unwrap();
    std::fs::remove_file(dir.path().join("model.safetensors")).unwrap();
    let (mut a, mut b, mut map) = (Vec::new(), Vec::new(), serde_json::Map::new());
    for (i, (k, t)) in all.into_iter().enumerate() {
        let file = if i % 2 == 0 { "model-00001-of-00002.safetensors" } else { "model-00002-of-00002.safetensors" };
        map.insert(k.clone(), serde_json::json!(file));
        if i % 2 == 0 { a.push((k, t)) } else { b.push((k, t)) }
    }
    st::save(&dir.path().join("model-00001-of-00002.safetensors"), &a, None).unwrap();
    st::save(&dir.path().join("model-00002-of-00002.safetensors"), &b, None).unwrap();
    let index = serde_json::json!({"metadata": {}, "weight_map": map});
    std::fs::write(dir.path().join("model.safetensors.index.json"), index.to_string()).unwrap();
    let loaded = load_phi(dir.path(), &LoadOptions::default()).unwrap();
    let ids = Tensor::randint(50, [1, 4], (Kind::Int64, Device::Cpu));
    assert!(loaded.model.forward(&ids, None).unwrap().equal(&m.forward(&ids, None).unwrap()));
    // A missing shard is named in the error.
    std::fs::remove_file(dir.path().join("model-00002-of-00002.safetensors")).unwrap();
    let err = format!("{:#}", load_phi(dir.path(), &LoadOptions::default()).err().unwrap());
    assert!(err.contains("model-00002-of-00002.safetensors"), "{err}");
}

#[test]
fn cuda_matches_cpu_when_available() {
    // Runs only where a GPU is present (the GPU machine); CI on CPUs prints and passes.
    if !tch::Cuda::is_available() {
        eprintln!("SKIPPED cuda_matches_cpu_when_available: no CUDA device");
        return;
    }
    let cuda = Device::Cuda(0);
    let (mut vs, m) = tiny_model(8);
    let mut spec = AttnSpec::new();
    spec.push_causal(3);
    spec.push_block(5);
    spec.push_block(5);
    let ids = Tensor::randint(50, [2, 13], (Kind::Int64, Device::Cpu));
    let mask = block_mask(&[&spec, &spec], 13, Device::Cpu).unwrap();
    let cpu = tch::no_grad(|| m.forward(&ids, Some(&mask))).unwrap();
    vs.set_device(cuda);
    let (ids_g, mask_g) = (ids.to_device(cuda), mask.to_device(cuda));
    let gpu = tch::no_grad(|| m.forward(&ids_g, Some(&mask_g))).unwrap().to_device(Device::Cpu);
    let err = max_rel(&gpu, &cpu);
    eprintln!("cuda fp32 vs cpu fp32: max rel err {err:.3e}");
    assert!(err < 1e-4);
    // KV cache on the GPU: 3 causal tokens, then two frames in one step each.
    let mut cache = KvCache::new(m.config(), 2, 16, Kind::Float, cuda).unwrap();
    let mut outs = Vec::new();
    tch::no_grad(|| {
        for (off, n, kind) in [(0, 3, ChunkAttention::Causal), (3, 5, ChunkAttention::Bidirectional), (8, 5, ChunkAttention::Bidirectional)] {
            let h = m.forward_chunk(&m.embed(&ids_g.narrow(1, off, n)).unwrap(), &mut cache, kind, None).unwrap();
            outs.push(m.lm_head(&h).unwrap().to_device(Device::Cpu));
        }
    });
    let err = max_rel(&Tensor::cat(&outs, 1), &cpu);
    eprintln!("cuda kv-cache vs cpu full: max rel err {err:.3e}");
    assert!(err < 1e-4);
    vs.bfloat16();
    let bf = tch::no_grad(|| m.forward(&ids_g, Some(&mask_g))).unwrap();
    assert_eq!(bf.kind(), Kind::BFloat16);
    let err = max_rel(&bf.to_kind(Kind::Float).to_device(Device::Cpu), &cpu);
    eprintln!("cuda bf16 vs cpu fp32: max rel err {err:.3e}");
    assert!(err < 5e-2);
}

/// A sealed pwm manifest for the `model.safetensors` of `dir`, holding `run_toml` as the config.
fn write_manifest(dir: &std::path::Path, run_toml: &str) {
    use crate::checkpoint::{FileEntry, Manifest};
    let (crc32c, bytes) = crate::io::durable::crc32c_file(&dir.join("model.safetensors")).unwrap();
    let mut m = Manifest {
        format: "pwm-checkpoint".into(),
        version: 1,
        step: 1,
        world_size: 1,
        code_version: "test".into(),
        created_unix: 0.0,
        trainer: serde_json::Value::Null,
        config: run_toml.into(),
        files: [("model.safetensors".to_string(), FileEntry { bytes, crc32c, rank: 0 })].into(),
        tensors: Default::default(),
        ranks: vec![],
        manifest_crc32c: None,
    };
    m.seal();
    std::fs::write(dir.join("manifest.json"), serde_json::to_vec(&m).unwrap()).unwrap();
}

#[test]
fn pwm_checkpoint_config_from_manifest_and_bad_dtype() {
    let (vs, m) = tiny_model(9);
    let dir = tempfile::tempdir().unwrap();
    save_hf(dir.path(), m.config(), &vs).unwrap();
    std::fs::remove_file(dir.path().join("config.json")).unwrap();
    // The engine's manifest stores the resolved run config as TOML text.
    let run_toml = format!("[run]\nseed = 1\n\n[model]\n{}", toml::to_string(m.config()).unwrap());
    write_manifest(dir.path(), &run_toml);
    let d = ModelDir::open(dir.path()).unwrap();
    assert_eq!((d.layout, &d.config), (CheckpointLayout::Pwm, m.config()));
    let nested = format!("[model]\nkind = \"world\"\n\n[model.transformer]\n{}", toml::to_string(m.config()).unwrap());
    write_manifest(dir.path(), &nested);
    assert_eq!(&ModelDir::open(dir.path()).unwrap().config, m.config());
    write_manifest(dir.path(), "[model]\nwidth = 3\n");
    let e = format!("{:#}", ModelDir::open(dir.path()).err().unwrap());
    assert!(e.contains("manifest.json") && e.contains("width"), "{e}");
    // A pwm checkpoint is read through its checksums: one changed weight byte is refused.
    write_manifest(dir.path(), &run_toml);
    let weights = dir.path().join("model.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    std::fs::write(&weights, &bytes).unwrap();
    let e = format!("{:#}", ModelDir::open(dir.path()).err().unwrap());
    assert!(e.contains("model.safetensors") && e.contains("corrupt"), "{e}");
    bytes[last] ^= 0x40;
    std::fs::write(&weights, &bytes).unwrap();

    // A tensor of a dtype pwm does not read (U16): the error names the file and the tensor.
    let odd = tempfile::tempdir().unwrap();
    let all = st::load_all(&dir.path().join("model.safetensors")).unwrap();
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = all
        .iter()
        .filter(|(k, _)| k != "lm_head.bias")
        .map(|(k, t)| (format!("showo.{k}"), t.size().iter().map(|&d| d as usize).collect(), st::tensor_bytes(t).unwrap()))
        .collect();
    let mut views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .map(|(k, shape, b)| (k.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), b).unwrap()))
        .collect();
    let u16_bytes = vec![0u8; 100];
    views.push(("showo.lm_head.bias".into(), safetensors::tensor::TensorView::new(safetensors::Dtype::U16, vec![50], &u16_bytes).unwrap()));
    let path = odd.path().join("pytorch_model.safetensors");
    safetensors::serialize_to_file(views, &None, &path).unwrap();
    let e = format!("{:#}", load_phi(odd.path(), &LoadOptions::default()).err().unwrap());
    assert!(e.contains("pytorch_model.safetensors") && e.contains("lm_head.bias") && e.contains("U16"), "{e}");
}

#[test]
fn backward_reaches_every_parameter_through_the_block_mask() {
    let (vs, m) = tiny_model(10);
    let mut spec = AttnSpec::new();
    spec.push_causal(2);
    spec.push_block(4);
    let ids = Tensor::randint(50, [2, 6], (Kind::Int64, Device::Cpu));
    let mask = block_mask(&[&spec, &spec], 6, Device::Cpu).unwrap();
    let logits = m.forward(&ids, Some(&mask)).unwrap();
    let loss = crate::loss::shifted_cross_entropy(&logits, &ids).unwrap();
    loss.backward();
    for (name, t) in vs.variables() {
        let g = t.grad();
        assert!(g.defined(), "{name} has no gradient");
        assert!(g.abs().sum(Kind::Float).double_value(&[]) > 0.0, "{name} has a zero gradient");
    }
}

#[test]
fn fixed_shape_steps_match_cached_chunks_and_survive_reuse() {
    let (_vs, m) = tiny_model(11);
    let prefill = Tensor::from_slice(&[3i64, 9, 14, 2, 7, 7, 30, 41, 5, 12]).view([1, 10]);
    let chunk = Tensor::from_slice(&[8i64, 1, 44, 19]).view([1, 4]);
    // Reference: the host-length path (prefill, then chunks appended with their masks).
    let mut cache = KvCache::new(m.config(), 1, 40, Kind::Float, Device::Cpu).unwrap();
    let mut fixed = KvCache::new(m.config(), 1, 40, Kind::Float, Device::Cpu).unwrap();
    tch::no_grad(|| {
        for c in [&mut cache, &mut fixed] {
            let _ = m.forward_embeds(&m.embed(&prefill).unwrap(), None, None, Some(c)).unwrap();
        }
        for attn in [ChunkAttention::Bidirectional, ChunkAttention::Causal, ChunkAttention::Bidirectional] {
            let want = m.forward_chunk(&m.embed(&chunk).unwrap(), &mut cache, attn, None).unwrap();
            fixed.sync_len_tensor().unwrap();
            let got = m.forward_fixed(&m.embed(&chunk).unwrap(), &mut fixed, attn).unwrap();
            fixed.advance(4).unwrap();
            assert!(max_rel(&got, &want) < 1e-5, "{attn:?}: {}", max_rel(&got, &want));
        }
    });

    // The decoder's greedy steps: the next token of a causal step, and the next frame's ids
    // (sod, argmax codes of rows 1..T-1, eod) of a bidirectional one; a reset decoder reused
    // for another prefix gives what a fresh one gives, and both give what the host-length path
    // gives. (The weights come from the global generator, which parallel tests share, so the
    // test checks against the reference path rather than against fixed ids.)
    let token = StepHead::NextToken { lo: 0, n: 20 };
    let frame = StepHead::NextFrame { sod: 45, eod: 46, codes_lo: 30, codes_n: 10 };
    let to_vec = |t: &Tensor| Vec::<i64>::try_from(t.view([-1])).unwrap();
    let start_token = Tensor::from_slice(&[4i64]).view([1, 1]);
    let run = |d: &mut Decoder, prefix: &Tensor| -> Vec<i64> {
        d.reset().unwrap();
        let _ = tch::no_grad(|| m.forward_embeds(&m.embed(prefix).unwrap(), None, None, Some(&mut d.cache))).unwrap();
        let t = d.step(&start_token, ChunkAttention::Causal, token).unwrap();
        let f = d.step(&chunk, ChunkAttention::Bidirectional, frame).unwrap();
        let f2 = d.step(&f, ChunkAttention::Bidirectional, frame).unwrap();
        [to_vec(&t), to_vec(&f), to_vec(&f2)].concat()
    };
    let reference = |prefix: &Tensor| -> Vec<i64> {
        let mut c = KvCache::new(m.config(), 1, 30, Kind::Float, Device::Cpu).unwrap();
        tch::no_grad(|| {
            let _ = m.forward_embeds(&m.embed(prefix).unwrap(), None, None, Some(&mut c)).unwrap();
            let mut chunk_step = |ids: &Tensor, attn, head: StepHead| {
                let h = m.forward_chunk(&m.embed(ids).unwrap(), &mut c, attn, None).unwrap();
                head.apply(&m, &h).unwrap()
            };
            let t = chunk_step(&start_token, ChunkAttention::Causal, token);
            let f = chunk_step(&chunk, ChunkAttention::Bidirectional, frame);
            let f2 = chunk_step(&f, ChunkAttention::Bidirectional, frame);
            [to_vec(&t), to_vec(&f), to_vec(&f2)].concat()
        })
    };
    let mut d = Decoder::new(&m, 30).unwrap();
    let first = run(&mut d, &prefill);
    let other = prefill.flip([1]);
    let reused = run(&mut d, &other);
    assert_eq!(d.calls, 6);
    assert_eq!(first, reference(&prefill));
    assert_eq!(reused, reference(&other));
    assert_eq!(reused, run(&mut Decoder::new(&m, 30).unwrap(), &other));
    assert_eq!((first[1], first[4], first[5]), (45, 46, 45), "frame ids are framed by sod / eod");
    assert!(first[2..4].iter().all(|&c| (30..40).contains(&c)));
    // An embeddings step (the planner's action queries: embeddings with some rows replaced)
    // gives the hidden states the host-length chunk path gives, twice on one decoder.
    let x = tch::no_grad(|| m.embed(&chunk).unwrap() * 0.5);
    let mut c = KvCache::new(m.config(), 1, 30, Kind::Float, Device::Cpu).unwrap();
    let mut d = Decoder::new(&m, 30).unwrap();
    tch::no_grad(|| {
        for cache in [&mut c, &mut d.cache] {
            let _ = m.forward_embeds(&m.embed(&prefill).unwrap(), None, None, Some(cache)).unwrap();
        }
    });
    for _ in 0..2 {
        let want = tch::no_grad(|| m.forward_chunk(&x, &mut c, ChunkAttention::Causal, None)).unwrap();
        let got = d.step_embeds(&x, ChunkAttention::Causal).unwrap();
        assert!(max_rel(&got, &want) < 1e-5, "embeddings step: {}", max_rel(&got, &want));
    }
    assert_eq!(d.cache.len(), 18);
    assert!(d.step_embeds(&chunk, ChunkAttention::Causal).is_err(), "ids are not embeddings");
    // A step that does not fit is an error, not a panic.
    let mut small = Decoder::new(&m, 12).unwrap();
    let _ = tch::no_grad(|| m.forward_embeds(&m.embed(&prefill).unwrap(), None, None, Some(&mut small.cache))).unwrap();
    assert!(small.step(&chunk, ChunkAttention::Bidirectional, frame).is_err());
}

#[test]
fn cuda_graph_capture_without_a_gpu_is_an_error() {
    if tch::Cuda::is_available() {
        return;
    }
    let mut ran = 0;
    let r = crate::runtime::cuda_graph::CudaGraph::capture(0, 1, &mut || {
        ran += 1;
        Ok(())
    });
    assert!(r.is_err());
    assert_eq!(ran, 0, "nothing runs when the capture cannot start");
    assert!(!crate::model::decode::graphs_enabled(Device::Cpu));
}

#[test]
fn prefix_attention_gives_the_mask_paths_loss_and_gradients() {
    // Two samples of different lengths (trailing [PAD]s from collation) with frame spans.
    let mut a = AttnSpec::new();
    a.push_causal(3);
    a.push_block(7);
    a.push_causal(2);
    a.push_block(7);
    let mut b = AttnSpec::new();
    b.push_block(5);
    b.push_causal(4);
    let l = a.len();
    let mask = block_mask(&[&a, &b], l, Device::Cpu).unwrap();
    let layout = crate::sequence::prefix_layout(&[&a, &b], l).expect("prefix-shaped");
    let ids = Tensor::randint(50, [2, l as i64], (Kind::Int64, Device::Cpu));
    // A loss over the real rows only, as every pwm loss is (pad rows' outputs differ by design).
    let real = Tensor::from_slice(&[vec![1f32; l], [vec![1f32; b.len()], vec![0f32; l - b.len()]].concat()].concat()).view([2, l as i64, 1]);
    let weights = Tensor::randn([2, l as i64, 50], (Kind::Float, Device::Cpu)) * &real;
    let run = |attention| {
        let cfg = PhiConfig { attention, ..tiny_cfg() };
        let (vs, m) = crate::test_support::seeded_phi(&cfg, 12, 0.2);
        let h = m.forward_batch(&m.embed(&ids).unwrap(), &mask, Some(&layout)).unwrap();
        let loss = (m.lm_head(&h).unwrap() * &weights).sum(Kind::Float);
        loss.backward();
        let mut grads: Vec<(String, Tensor)> = vs.variables().into_iter().map(|(n, t)| (n, t.grad())).collect();
        grads.sort_by(|x, y| x.0.cmp(&y.0));
        (loss.double_value(&[]), grads)
    };
    let (loss_mask, g_mask) = run(crate::config::AttentionKernel::Mask);
    let (loss_prefix, g_prefix) = run(crate::config::AttentionKernel::Prefix);
    assert!(crate::runtime::prefix_attention::compiled(), "this test needs the prefix-attention shim");
    assert!((loss_mask - loss_prefix).abs() <= 1e-5 * loss_mask.abs().max(1.0), "loss {loss_mask} vs {loss_prefix}");
    // fp32 summed in another order: the small qk-LayerNorm biases' gradients part by up to about
    // 1.3e-5 of their largest element on some draws of the inputs (the suite's threads share
    // libtorch's generator, so the draw varies from run to run); a wrong mask parts by O(1).
    for ((name, gm), (_, gp)) in g_mask.iter().zip(&g_prefix) {
        assert!(max_rel(gp, gm) < 1e-4, "{name}: relative gradient difference {:e}", max_rel(gp, gm));
    }
    // The comparison can fail: plain causal attention (the spans ignored) changes the loss.
    let causal = crate::sequence::PrefixLayout { len: l, spans: vec![vec![], vec![]] };
    let cfg = PhiConfig { attention: crate::config::AttentionKernel::Prefix, ..tiny_cfg() };
    let (_vs, m) = crate::test_support::seeded_phi(&cfg, 12, 0.2);
    let h = tch::no_grad(|| m.forward_batch(&m.embed(&ids).unwrap(), &mask, Some(&causal))).unwrap();
    let loss_causal = (m.lm_head(&h).unwrap() * &weights).sum(Kind::Float).double_value(&[]);
    assert!((loss_causal - loss_mask).abs() > 1e-3 * loss_mask.abs().max(1.0), "causal {loss_causal} vs mask {loss_mask}");
}

/// The linear layers' backward adds dW into the flat gradient buffer in its own GEMM
/// (`runtime::linear_grad`): over two backward passes into bound gradients, the buffer equals
/// what autograd's separate adds give (`PWM_GRAD_INTO_SLOT=0`), and the fused path ran.
#[cfg(all(pwm_linear_grad, pwm_grad_hooks))]
#[test]
fn weight_gradients_accumulated_by_the_gemms_equal_autograds_adds() {
    use crate::optim::{default_decay_rule, FlatParams};
    use crate::runtime::linear_grad;
    let cfg = tiny_cfg();
    let ids = Tensor::from_slice(&(0..24).map(|i| (i * 7) % 50).collect::<Vec<i64>>()).view([2, 12]);
    let weights = Tensor::from_slice(&(0..2 * 12 * 50).map(|i| ((i as f32) * 0.37).sin()).collect::<Vec<f32>>()).view([2, 12, 50]);
    // `shared`: a block's q, k, v and fc1 as one node (PWM_SHARED_INPUT_GRAD).
    let run = |into_slot: bool, shared: bool| {
        std::env::set_var("PWM_GRAD_INTO_SLOT", if into_slot { "1" } else { "0" });
        std::env::set_var("PWM_SHARED_INPUT_GRAD", if shared { "1" } else { "0" });
        let (vs, m) = crate::test_support::seeded_phi(&cfg, 21, 0.2);
        let mut flat = FlatParams::adopt(vs.variables().into_iter().collect(), default_decay_rule).unwrap();
        flat.preset_grads().unwrap();
        let (before, shared_before) = (linear_grad::accumulated_in_place(), linear_grad::shared_input_backwards());
        for _ in 0..2 {
            (m.forward(&ids, None).unwrap() * &weights).sum(Kind::Float).backward();
        }
        (flat.grad.copy(), linear_grad::accumulated_in_place() - before, linear_grad::shared_input_backwards() - shared_before)
    };
    let (fused, fused_calls, shared_nodes) = run(true, true);
    let (separate, _, _) = run(true, false);
    let (plain, _, _) = run(false, false);
    std::env::remove_var("PWM_GRAD_INTO_SLOT");
    std::env::remove_var("PWM_SHARED_INPUT_GRAD");
    // Every layer's q, k, v, dense, fc1 and fc2 and the head, twice; every block's shared node.
    let linears = 6 * cfg.num_layers + 1;
    assert!(fused_calls >= 2 * linears, "{fused_calls} in-place accumulations, expected at least {}", 2 * linears);
    assert!(shared_nodes >= 2 * cfg.num_layers, "{shared_nodes} shared-input backwards, expected at least {}", 2 * cfg.num_layers);
    assert!(plain.abs().sum(Kind::Double).double_value(&[]) > 0.0);
    assert!(max_rel(&fused, &plain) < 1e-5, "relative difference {:e}", max_rel(&fused, &plain));
    assert!(max_rel(&separate, &plain) < 1e-5, "separate linears: relative difference {:e}", max_rel(&separate, &plain));
}
