//! A prefill through the spans (`Phi::prefill_batch`): the chunk attends through the training
//! kernel over its own keys instead of the mask, and the cache it leaves serves later steps
//! exactly as the masked prefill's does.

use super::*;
use crate::config::AttentionKernel;
use crate::model::ChunkAttention;

#[test]
fn a_prefill_through_the_spans_equals_the_masked_one_and_so_do_the_steps_after_it() {
    assert!(crate::runtime::prefix_attention::compiled(), "this test needs the prefix-attention shim");
    // Prompt, a frame, a command, a frame: the planner's prefill shape.
    let mut spec = AttnSpec::new();
    spec.push_causal(3);
    spec.push_block(7);
    spec.push_causal(2);
    spec.push_block(7);
    let l = spec.len();
    let mask = block_mask(&[&spec], l, Device::Cpu).unwrap();
    let spans = crate::sequence::prefix_layout(&[&spec], l).expect("prefix-shaped");
    let cfg = PhiConfig { attention: AttentionKernel::Prefix, ..tiny_cfg() };
    let (_vs, m) = crate::test_support::seeded_phi(&cfg, 21, 0.2);
    let ids = Tensor::randint(50, [1, l as i64], (Kind::Int64, Device::Cpu));
    let chunk = Tensor::randint(50, [1, 4], (Kind::Int64, Device::Cpu));
    let new_cache = || KvCache::new(m.config(), 1, 40, Kind::Float, Device::Cpu).unwrap();
    tch::no_grad(|| {
        let (mut masked, mut spanned) = (new_cache(), new_cache());
        let want = m.forward_embeds(&m.embed(&ids).unwrap(), Some(&mask), None, Some(&mut masked)).unwrap();
        let got = m.prefill_batch(&m.embed(&ids).unwrap(), &mask, Some(&spans), &mut spanned).unwrap();
        assert!(max_rel(&got, &want) < 1e-5, "prefill: {:e}", max_rel(&got, &want));
        assert_eq!(spanned.len(), l as i64);
        // Later chunks read the cache the prefill wrote.
        for attn in [ChunkAttention::Bidirectional, ChunkAttention::Causal] {
            let want = m.forward_chunk(&m.embed(&chunk).unwrap(), &mut masked, attn, None).unwrap();
            let got = m.forward_chunk(&m.embed(&chunk).unwrap(), &mut spanned, attn, None).unwrap();
            assert!(max_rel(&got, &want) < 1e-5, "{attn:?} step after the prefill: {:e}", max_rel(&got, &want));
        }
        // The spans are what the prefill attended through: without them (plain causal runs)
        // the frames' rows change, whatever the mask says.
        let causal = crate::sequence::PrefixLayout { len: l, spans: vec![vec![]] };
        let plain = m.prefill_batch(&m.embed(&ids).unwrap(), &mask, Some(&causal), &mut new_cache()).unwrap();
        assert!(max_rel(&plain, &want) > 1e-3, "causal runs gave the masked prefill's states");
        // Only an empty cache takes a prefill.
        let e = m.prefill_batch(&m.embed(&ids).unwrap(), &mask, Some(&spans), &mut spanned).unwrap_err().to_string();
        assert!(e.contains("already holds") && e.contains("reset"), "{e}");
    });
}
