//! The optimizer step beside the next forward (`optim.overlap_next_forward`; docs/ENGINE.md).
//!
//! AdamW reads and writes 28 bytes a parameter: about 10 ms of a paper-scale step at an H200's
//! memory bandwidth, with the tensor cores idle. The next step's forward is the opposite: GEMMs
//! bound by the tensor cores. So the step is issued on a side stream, a stage at a time in the
//! order the forward reads the parameters ([`ParamStages`]), each stage's gradients zeroed
//! behind it, and the forward waits, layer by layer, only for the stages it is about to read
//! (`runtime::param_gate`). The first stage (the embeddings and the task's heads, read before
//! the first layer) runs on the whole card; the later ones on `max_blocks` multiprocessors,
//! leaving the others to the forward. The values are the plain step's, bit for bit: the same
//! element-wise update over a partition of the buffer (`AdamW::step_part`).

use super::{AdamW, FlatParams};
use crate::runtime::cuda_graph::{SideStream, StreamMarker};
use crate::runtime::fused_ops::AdamWScalars;
use crate::runtime::param_gate;
use anyhow::{bail, Result};
use std::ops::Range;
use tch::{Device, Tensor};

/// Which elements of the flat buffer each forward stage reads: stage 0 everything outside the
/// decoder layers and the output (read first), stage `1 + i` the parameters under
/// `model.layers.{i}.`, the last stage `model.final_layernorm.` and `lm_head.`. Together the
/// ranges partition `[0, used_len)`: each slot's range runs to the next slot (its alignment
/// hole, zeros, goes with it).
#[derive(Debug, Clone, PartialEq)]
pub struct ParamStages {
    stages: Vec<Vec<Range<i64>>>,
}

/// The stage of parameter `name` in a model of `layers` decoder layers (see [`ParamStages`]).
fn stage_of(name: &str, layers: usize) -> usize {
    if let Some(rest) = name.strip_prefix("model.layers.") {
        if let Some(i) = rest.split('.').next().and_then(|i| i.parse::<usize>().ok()) {
            if i < layers {
                return 1 + i;
            }
        }
        return 0;
    }
    if name.starts_with("model.final_layernorm.") || name.starts_with("lm_head.") {
        return layers + 1;
    }
    0
}

impl ParamStages {
    pub fn new(flat: &FlatParams, layers: usize) -> Self {
        let mut stages: Vec<Vec<Range<i64>>> = vec![Vec::new(); layers + 2];
        let slots = &flat.slots;
        for (i, slot) in slots.iter().enumerate() {
            let end = slots.get(i + 1).map_or(flat.used_len(), |next| next.offset);
            let ranges = &mut stages[stage_of(&slot.name, layers)];
            match ranges.last_mut() {
                Some(last) if last.end == slot.offset => last.end = end,
                _ => ranges.push(slot.offset..end),
            }
        }
        Self { stages }
    }

    pub fn stages(&self) -> &[Vec<Range<i64>>] {
        &self.stages
    }
}

/// The pipelined step of one run: the stage plan, the device and the multiprocessors the later
/// stages may take.
#[derive(Debug)]
pub struct PipelinedStep {
    plan: ParamStages,
    device: usize,
    max_blocks: i64,
}

impl PipelinedStep {
    /// For `flat` on `device` (CUDA), the later stages on `sms` multiprocessors.
    pub fn new(flat: &FlatParams, layers: usize, device: Device, sms: u32) -> Result<Self> {
        let Device::Cuda(index) = device else { bail!("the optimizer step beside the next forward needs a CUDA device, not {device:?}") };
        if sms == 0 {
            bail!("optim.overlap_sms = 0: the step needs at least one multiprocessor");
        }
        Ok(Self { plan: ParamStages::new(flat, layers), device: index, max_blocks: i64::from(sms) })
    }

    /// Issues the AdamW step of `lr` on `grad` × `grad_scale` (the whole unsharded buffer) on
    /// the side stream, stage by stage, each stage's gradients zeroed after it, and arms the
    /// parameter gate. Returns at once; the main stream waits through the gate.
    pub fn step(&self, opt: &mut AdamW, lr: f64, grad: &Tensor, grad_scale: f64, flat: &FlatParams) -> Result<()> {
        if opt.shard != (0..flat.used_len()) {
            bail!("the optimizer step beside the next forward needs the whole buffer (it is not for ZeRO-1 shards)");
        }
        param_gate::join()?;
        let s = opt.begin_step(lr, grad_scale);
        let mut markers = Vec::with_capacity(self.plan.stages.len());
        {
            let _side = SideStream::enter(self.device)?;
            for (k, ranges) in self.plan.stages.iter().enumerate() {
                let part_scalars = AdamWScalars { max_blocks: if k == 0 { 0 } else { self.max_blocks }, ..s };
                for r in ranges {
                    opt.step_part(&part_scalars, r.clone(), grad, &flat.data)?;
                    let _ = flat.grad.narrow(0, r.start, r.end - r.start).zero_();
                }
                markers.push(StreamMarker::record(self.device)?);
            }
        }
        param_gate::arm(markers)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    fn var(shape: &[i64]) -> Tensor {
        Tensor::zeros(shape, (Kind::Float, Device::Cpu))
    }

    #[test]
    fn the_stages_partition_the_buffer_in_the_forwards_order() {
        let names = [
            ("lm_head.weight", vec![10, 4]),
            ("model.embed_tokens.weight", vec![10, 4]),
            ("model.final_layernorm.weight", vec![4]),
            ("model.layers.0.mlp.fc1.weight", vec![8, 4]),
            ("model.layers.0.input_layernorm.weight", vec![4]),
            ("model.layers.1.mlp.fc1.weight", vec![8, 4]),
            ("model.layers.1.input_layernorm.bias", vec![4]),
            ("heads.ego.weight", vec![3, 4]),
            ("model.layers.7.mlp.fc1.weight", vec![2, 2]),
        ];
        let vars = names.iter().map(|(n, s)| (n.to_string(), var(s))).collect();
        let flat = FlatParams::adopt_padded(vars, super::super::default_decay_rule, 1, 8).unwrap();
        let plan = ParamStages::new(&flat, 2);
        assert_eq!(plan.stages().len(), 4);
        // Every element in exactly one stage.
        let mut covered = vec![0u8; flat.used_len() as usize];
        for r in plan.stages().iter().flatten() {
            for c in &mut covered[r.start as usize..r.end as usize] {
                *c += 1;
            }
        }
        assert!(covered.iter().all(|&c| c == 1), "{covered:?}");
        let stage_holding = |name: &str| {
            let slot = flat.slots.iter().find(|s| s.name == name).unwrap();
            plan.stages().iter().position(|rs| rs.iter().any(|r| r.contains(&slot.offset))).unwrap()
        };
        assert_eq!(stage_holding("model.embed_tokens.weight"), 0);
        assert_eq!(stage_holding("heads.ego.weight"), 0);
        // A layer past the model's count is not a decoder layer of it: read first, to be safe.
        assert_eq!(stage_holding("model.layers.7.mlp.fc1.weight"), 0);
        assert_eq!(stage_holding("model.layers.0.mlp.fc1.weight"), 1);
        assert_eq!(stage_holding("model.layers.0.input_layernorm.weight"), 1);
        assert_eq!(stage_holding("model.layers.1.input_layernorm.bias"), 2);
        assert_eq!(stage_holding("lm_head.weight"), 3);
        assert_eq!(stage_holding("model.final_layernorm.weight"), 3);
    }

    #[test]
    fn the_pipelined_step_wants_a_cuda_device() {
        let flat = FlatParams::adopt_padded(vec![("w".into(), var(&[2, 2]))], super::super::default_decay_rule, 1, 8).unwrap();
        let err = PipelinedStep::new(&flat, 1, Device::Cpu, 40).unwrap_err();
        assert!(err.to_string().contains("needs a CUDA device"), "{err}");
    }
}
