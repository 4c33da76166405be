//! Planner tests on a tiny model and a hand-built planning sequence: the slots receive their
//! embeddings, the action head reads exactly the last m positions, and the KV-cached planning
//! loop equals a teacher-forced full forward of the sequence it generated.

use super::config::HeadsConfig;
use super::example::{collate_examples, PlanningExample};
use super::heads::PlanningHeads;
use super::batched::plan_batch;
use super::infer::plan;
use super::PlannerModel;
use crate::model::Phi;
use crate::sequence::planning::{build_planning_sample, PlanningInput};
use crate::vocab::{VocabConfig, VocabLayout, NUM_NAMED_SPECIALS};
use tch::{nn::VarStore, Device, Kind, Tensor};

fn layout() -> VocabLayout {
    VocabLayout::new(&VocabConfig {
        text_vocab_size: 20,
        sot_eot_id: 19,
        num_specials: NUM_NAMED_SPECIALS,
        context_codebook_size: 8,
        dynamic_codebook_size: 8,
        showo_compat_ids: false,
    })
    .unwrap()
}

fn model(layout: &VocabLayout) -> (VarStore, PlannerModel) {
    let vs = VarStore::new(Device::Cpu);
    let cfg = crate::test_support::tiny_phi_config(layout.total() as i64, 32, 4, 256);
    let phi = Phi::new(&vs.root(), &cfg).unwrap();
    let heads = PlanningHeads::new(&vs.root(), 32, &[1.0, 2.0, 0.5, 1.0], 3, 2, &HeadsConfig { ego_hidden: 16, action_hidden: 16, output_scale: 1.0, ego_input_scale: vec![] }).unwrap();
    // Every weight from a ChaCha stream (the action queries non-zero, so that writing them is
    // visible), whatever the other test threads draw from libtorch's generator.
    crate::test_support::reseed_variables(&vs, 5, 0.2);
    (vs, PlannerModel { phi, heads })
}

fn example(layout: &VocabLayout, answer: &[u32], future: &[Vec<u32>]) -> PlanningExample {
    example_with(layout, &[3, 4, 5], 2, Some(answer), future)
}

/// An example with its own system prompt, `history_frames` history frames and optional answer.
fn example_with(layout: &VocabLayout, system_prompt: &[u32], history_frames: usize, answer: Option<&[u32]>, future: &[Vec<u32>]) -> PlanningExample {
    let history: Vec<Vec<u32>> = (0..history_frames as u32).map(|k| vec![1 + k % 3, 2, 3 + k % 4]).collect();
    let input = PlanningInput {
        system_prompt,
        history_context: &[1, 2],
        history: &history,
        current_context: &[3, 4],
        with_ego: true,
        answer,
        future,
        num_act: 4,
        num_queries: 3,
    };
    let (sample, slots) = build_planning_sample(layout, &input).unwrap();
    PlanningExample { sample, slots, clip: 0, current: 0, command: 1, ego: vec![0.5, -1.0, 2.0, 0.1], target: vec![0.0; 6], target_valid: vec![true; 3] }
}

#[test]
fn slots_receive_their_embeddings() {
    let l = layout();
    let (_vs, m) = model(&l);
    let ex = example(&l, &[7, 8], &[vec![1, 2, 3], vec![4, 5, 6]]);
    let pb = collate_examples(std::slice::from_ref(&ex), &l, 2, Device::Cpu).unwrap();
    let tokens = m.phi.embed(&pb.batch.ids_BL).unwrap();
    let x = m.heads.fill_slots(&tokens, &pb.slots).unwrap();
    let row = |t: &Tensor, p: usize| t.get(0).get(p as i64);
    let vars: std::collections::HashMap<String, Tensor> = _vs.variables().into_iter().collect();
    let close = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]) < 1e-6;
    assert!(close(&row(&x, ex.slots.command), &vars["planner.command_embed"].get(1)), "command 1's row at the command slot");
    let ego = m.heads.ego_mlp(&Tensor::from_slice(&ex.ego).view([1, 4])).unwrap().get(0);
    assert!(close(&row(&x, ex.slots.ego.unwrap()), &ego), "ego MLP output at the ego slot");
    let queries = &vars["planner.action_queries"];
    let n = ex.sample.len();
    assert_eq!(ex.slots.action_queries, vec![n - 3, n - 2, n - 1], "the queries are the last m positions");
    for (k, &p) in ex.slots.action_queries.iter().enumerate() {
        assert!(close(&row(&x, p), &queries.get(k as i64)));
    }
    // The fourth-last <|act|> keeps its token embedding, as does every other position.
    let changed: Vec<usize> = (0..n).filter(|&p| !close(&row(&x, p), &row(&tokens, p))).collect();
    let mut want = vec![ex.slots.command, ex.slots.ego.unwrap()];
    want.extend(&ex.slots.action_queries);
    assert_eq!(changed, want);
}

#[test]
fn action_head_reads_exactly_the_query_positions() {
    let l = layout();
    let (_vs, m) = model(&l);
    let ex = example(&l, &[7, 8], &[vec![1, 2, 3], vec![4, 5, 6]]);
    let pb = collate_examples(std::slice::from_ref(&ex), &l, 2, Device::Cpu).unwrap();
    let n = ex.sample.len() as i64;
    let h = Tensor::randn([1, n, 32], (Kind::Float, Device::Cpu));
    let base = m.heads.waypoints(&h, &pb.slots.query_pos_BM).unwrap();
    for p in 0..n {
        let h2 = h.copy();
        let _ = h2.get(0).get(p).f_add_scalar_(3.0).unwrap();
        let moved = (m.heads.waypoints(&h2, &pb.slots.query_pos_BM).unwrap() - &base).abs().max().double_value(&[]) > 1e-6;
        assert_eq!(moved, ex.slots.action_queries.contains(&(p as usize)), "position {p}");
    }
}

#[test]
fn cached_plan_equals_the_full_forward_of_its_own_output() {
    let l = layout();
    let (_vs, m) = model(&l);
    let seed = vec![1u32, 2, 3];
    let ex = example(&l, &[7, 8], &[seed.clone(), vec![4, 5, 6], vec![0, 1, 2]]);
    let pb = collate_examples(std::slice::from_ref(&ex), &l, 2, Device::Cpu).unwrap();
    let out = plan(&m, &l, &ex, &pb, 5).unwrap();
    assert_eq!(out.frames.len(), 2, "two forecast frames after the seed");
    // Rebuild the sequence with what the loop generated and run it uncached in one call.
    let answer: Vec<u32> = out.answer.iter().copied().filter(|&t| t != l.eot()).collect();
    let mut future = vec![seed];
    future.extend(out.frames.iter().cloned());
    let replay = example(&l, &answer, &future);
    let rb = collate_examples(std::slice::from_ref(&replay), &l, 2, Device::Cpu).unwrap();
    let (_, wp) = tch::no_grad(|| m.forward(&rb)).unwrap();
    let cached = Tensor::from_slice(&out.waypoints.iter().flatten().map(|&v| v as f32).collect::<Vec<_>>()).view([1, 3, 2]);
    let diff = (wp - cached).abs().max().double_value(&[]);
    assert!(diff < 1e-4, "cached plan vs full forward: {diff}");
    // prefill + answer tokens (+ eot) + 3 frames + the action chunk.
    let text_calls = out.answer.len() + usize::from(out.answer.last() != Some(&l.eot()));
    assert_eq!(out.forward_calls, 1 + text_calls + 3 + 1);
}

#[test]
fn batched_plan_equals_each_batch_1_plan() {
    let l = layout();
    let (_vs, m) = model(&l);
    let future = |k: u32| vec![vec![1u32, 2, 3], vec![4, 5, k % 8], vec![0, k % 8, 2]];
    // Prompts of three lengths (system prompt and history differ); one example has no answer,
    // so its row feeds dead columns while the others generate text.
    let exs = [
        example_with(&l, &[3, 4, 5], 2, Some(&[7, 8]), &future(1)),
        example_with(&l, &[3, 4, 5, 6, 7, 8, 9], 3, Some(&[7]), &future(2)),
        example_with(&l, &[5], 1, None, &future(3)),
    ];
    let lens: std::collections::BTreeSet<usize> = exs.iter().map(|e| e.sample.len()).collect();
    assert_eq!(lens.len(), 3, "the prompts differ in length");
    let pbs: Vec<_> = exs.iter().map(|e| collate_examples(std::slice::from_ref(e), &l, 2, Device::Cpu).unwrap()).collect();
    let items: Vec<_> = exs.iter().zip(&pbs).collect();
    let max_answer = 4;
    let batched = plan_batch(&m, &l, &items, max_answer).unwrap();
    assert_eq!(batched.len(), 3);
    for (i, ((ex, pb), got)) in items.iter().zip(&batched).enumerate() {
        let want = plan(&m, &l, ex, pb, max_answer).unwrap();
        assert_eq!(got.answer, want.answer, "example {i}: answer");
        assert_eq!(got.frames, want.frames, "example {i}: forecast frames");
        assert_eq!(got.forward_calls, want.forward_calls, "example {i}: forward calls");
        assert_eq!(got.frames.len(), 2, "example {i}: two forecast frames");
        // fp32 rounding only: the batched kernels sum in another order (planner::batched docs).
        let diff = got.waypoints.iter().flatten().zip(want.waypoints.iter().flatten()).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(diff < 1e-5, "example {i}: waypoints differ by {diff}");
        assert_eq!(got.waypoints.len(), want.waypoints.len());
    }
    assert!(batched[2].answer.is_empty() && !batched[0].answer.is_empty(), "the answerless row generated no text");
    // The order of the batch does not matter.
    let reversed: Vec<_> = items.iter().rev().copied().collect();
    let rev = plan_batch(&m, &l, &reversed, max_answer).unwrap();
    for (a, b) in rev.iter().rev().zip(&batched) {
        assert_eq!((&a.answer, &a.frames), (&b.answer, &b.frames));
    }
}
