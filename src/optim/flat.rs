//! Flat parameter and gradient buffers.
//!
//! Every trainable parameter of a model becomes a view into ONE contiguous buffer, and every
//! gradient a view into one flat gradient buffer. The optimizer step is then a handful of large
//! kernels over the buffer, the gradient all-reduce one call per bucket, clipping one norm, and
//! ZeRO sharding a slice (docs/ENGINE.md, "Parameters, optimizer, precision").
//!
//! How (tch 0.24): `set_data` makes each existing VarStore variable share the buffer's storage,
//! so the model's own tensors are re-pointed in place and keep their autograd identity. After the
//! first backward each `.grad()` is re-pointed into the flat gradient buffer with
//! `set_source_tensor_`, after which autograd accumulates straight into it.

use super::deferred_zero::{self, DeferredZero};
use anyhow::{bail, Result};
use tch::{Device, Kind, Tensor};

/// One parameter's place in the flat buffer.
#[derive(Debug)]
pub struct ParamSlot {
    /// Hierarchical name (equals the checkpoint key, e.g. `model.layers.0.mlp.fc1.weight`).
    pub name: String,
    pub offset: i64,
    pub numel: i64,
    pub shape: Vec<i64>,
    /// Whether decoupled weight decay applies (not for biases and norm weights).
    pub decay: bool,
    /// The model's own variable, now a view into the flat buffer.
    pub var: Tensor,
}

/// Where a training run's parameters start in the flat buffer: every slot's offset is a multiple
/// of 64 elements (128 bytes in bf16, 256 in fp32).
///
/// Why: packed end to end, one odd-length parameter shifts every later one off the 16-byte
/// alignment cuBLAS and the vectorised kernels need. The paper model's `lm_head.bias` has 66 690
/// elements, so every bias after it sat at 4-byte alignment, and cuBLASLt ran each forward
/// GEMM with its bias epilogue as an sm80 `align2` kernel: 67 ms of a 261 ms H100 step
/// (benches/RESULTS.md, round 5). The holes are zeros and never a parameter; the whole model
/// loses at most 63 elements per parameter.
pub const SLOT_ALIGN: i64 = 64;

/// All trainable parameters of a model in one buffer; decayed parameters first, then the rest,
/// each part in name order, so the layout is deterministic and weight decay is a single
/// `narrow` of the buffer.
#[derive(Debug)]
pub struct FlatParams {
    pub slots: Vec<ParamSlot>,
    /// Flat parameters, in the model's dtype: [N + padding]. The padding (zeros, never a
    /// parameter) rounds the length up to a multiple of the data-parallel world size, so ZeRO-1
    /// shards are equal slices (see `dist::shard_range`).
    pub data: Tensor,
    /// Flat gradients, same dtype and layout: [N + padding].
    pub grad: Tensor,
    /// Elements that belong to parameters.
    param_count: i64,
    /// The end of the last parameter: `[0, used_len)` holds every parameter (and the alignment
    /// holes between them), `[used_len, padded_len)` only the world-size padding.
    used_len: i64,
    /// Elements `[0, decay_len)` are weight-decayed (holes included: they stay zero).
    pub decay_len: i64,
    grads_bound: bool,
    /// Which gradients the GEMMs overwrite instead of the step's zeroing (made once the
    /// gradients are bound, when [`deferred_zero::enabled`]).
    deferred: Option<DeferredZero>,
    /// Whether [`Self::zero_grads`] may defer at all (see [`Self::zero_eagerly`]).
    may_defer: bool,
}

/// The usual rule (nanoGPT, torchtitan): tensors of fewer than two dimensions (biases, norm
/// weights and biases) get no weight decay.
pub fn default_decay_rule(_name: &str, var: &Tensor) -> bool {
    var.dim() >= 2
}

impl FlatParams {
    /// Packs `vars` (name, variable) end to end into a flat buffer (no alignment: the
    /// tokenizer's discriminator, whose checkpoints store this buffer whole). All must share
    /// dtype and device.
    pub fn adopt(vars: Vec<(String, Tensor)>, decay_rule: impl Fn(&str, &Tensor) -> bool) -> Result<Self> {
        Self::adopt_padded(vars, decay_rule, 1, 1)
    }

    /// As [`Self::adopt`], every slot starting at a multiple of `align` elements ([`SLOT_ALIGN`]
    /// for training) and the buffers padded to a multiple of `multiple` elements.
    pub fn adopt_padded(mut vars: Vec<(String, Tensor)>, decay_rule: impl Fn(&str, &Tensor) -> bool, multiple: i64, align: i64) -> Result<Self> {
        if vars.is_empty() {
            bail!("model has no trainable parameters");
        }
        let kind = vars[0].1.kind();
        let device = vars[0].1.device();
        for (name, v) in &vars {
            if v.kind() != kind || v.device() != device {
                bail!("parameter {name} is {:?} on {:?}, expected {kind:?} on {device:?} like the others", v.kind(), v.device());
            }
        }
        vars.sort_by(|a, b| {
            let (da, db) = (decay_rule(&a.0, &a.1), decay_rule(&b.0, &b.1));
            db.cmp(&da).then_with(|| a.0.cmp(&b.0))
        });
        let decays: Vec<bool> = vars.iter().map(|(n, v)| decay_rule(n, v)).collect();
        let numels: Vec<i64> = vars.iter().map(|(_, v)| v.numel() as i64).collect();
        let offsets = aligned_offsets(&numels, align);
        let used_len = offsets.last().zip(numels.last()).map_or(0, |(o, n)| o + n);
        let m = multiple.max(1);
        let total = (used_len + m - 1) / m * m;
        let data = Tensor::zeros([total], (kind, device));
        let mut slots = Vec::with_capacity(vars.len());
        let mut decay_len = 0;
        tch::no_grad(|| {
            for (((name, mut var), offset), decay) in vars.into_iter().zip(offsets).zip(decays) {
                let numel = var.numel() as i64;
                let shape = var.size();
                let mut view = data.narrow(0, offset, numel).view(shape.as_slice());
                view.copy_(&var);
                var.set_data(&view);
                if decay {
                    decay_len = offset + numel;
                }
                slots.push(ParamSlot { name, offset, numel, shape, decay, var });
            }
        });
        let grad = Tensor::zeros([total], (kind, device));
        Ok(Self { slots, data, grad, param_count: numels.iter().sum(), used_len, decay_len, grads_bound: false, deferred: None, may_defer: true })
    }

    /// Number of trainable elements.
    pub fn param_count(&self) -> i64 {
        self.param_count
    }

    /// The end of the last parameter in the buffers (the parameters plus the alignment holes).
    pub fn used_len(&self) -> i64 {
        self.used_len
    }

    /// Every slot's offset had the parameters been packed end to end, in slot order: the layout
    /// of checkpoints written before [`SLOT_ALIGN`], which [`Self::from_packed`] reads.
    pub fn packed_offsets(&self) -> Vec<i64> {
        aligned_offsets(&self.slots.iter().map(|s| s.numel).collect::<Vec<_>>(), 1)
    }

    /// A buffer laid out packed (see [`Self::packed_offsets`], at least `param_count` long)
    /// moved into this layout: `[used_len]`, zeros in the holes.
    pub fn from_packed(&self, packed: &Tensor) -> Result<Tensor> {
        if packed.size()[0] < self.param_count {
            bail!("a packed buffer of {} elements cannot hold {} parameters", packed.size()[0], self.param_count);
        }
        let out = Tensor::zeros([self.used_len], (packed.kind(), packed.device()));
        tch::no_grad(|| {
            for (slot, from) in self.slots.iter().zip(self.packed_offsets()) {
                out.narrow(0, slot.offset, slot.numel).copy_(&packed.narrow(0, from, slot.numel));
            }
        });
        Ok(out)
    }

    /// Length of the padded buffers.
    pub fn padded_len(&self) -> i64 {
        self.data.size()[0]
    }

    pub fn kind(&self) -> Kind {
        self.data.kind()
    }

    pub fn device(&self) -> Device {
        self.data.device()
    }

    /// Makes every parameter's `.grad()` a view into [`Self::grad`]. Call after each backward;
    /// it does work only the first time (or for parameters that had no gradient yet), copying
    /// the gradient that backward produced into the flat buffer before re-pointing it.
    /// Parameters that got no gradient keep zeros in the flat buffer.
    pub fn bind_grads(&mut self) {
        if self.grads_bound {
            return;
        }
        let mut all = true;
        tch::no_grad(|| {
            for slot in &self.slots {
                let mut g = slot.var.grad();
                if !g.defined() {
                    all = false;
                    continue;
                }
                let mut view = self.grad.narrow(0, slot.offset, slot.numel).view(slot.shape.as_slice());
                if g.data_ptr() == view.data_ptr() {
                    continue;
                }
                view.copy_(&g);
                let _ = g.set_source_tensor_(&view);
            }
        });
        self.grads_bound = all;
    }

    /// Points every parameter's `.grad` into [`Self::grad`] now, before any backward, so the
    /// first backward already accumulates into the flat buffer (what overlapped reduction needs:
    /// a bucket is reduced while backward runs, so no gradient may land elsewhere). Needs the
    /// gradient-hook shim.
    pub fn preset_grads(&mut self) -> Result<()> {
        for slot in &self.slots {
            let view = self.grad.narrow(0, slot.offset, slot.numel).view(slot.shape.as_slice());
            crate::runtime::grad_hooks::set_grad(&slot.var, &view).map_err(|e| e.context(format!("parameter {}", slot.name)))?;
        }
        self.grads_bound = true;
        Ok(())
    }

    /// Whether every parameter's `.grad` is a view into [`Self::grad`].
    pub fn grads_bound(&self) -> bool {
        self.grads_bound
    }

    /// The element range of every parameter in the flat buffers, in slot order.
    pub fn spans(&self) -> Vec<std::ops::Range<usize>> {
        self.slots.iter().map(|s| s.offset as usize..(s.offset + s.numel) as usize).collect()
    }

    /// Zeroes the gradients before a step's first backward: every one at once (one kernel over
    /// the flat buffer), or, once the gradients are bound and [`deferred_zero::enabled`], all but
    /// those the GEMMs overwrite ([`deferred_zero`]; the caller then calls [`Self::settle_grads`]
    /// after each backward).
    pub fn zero_grads(&mut self) {
        if self.grads_bound && self.may_defer && deferred_zero::enabled() {
            let (grad, slots) = (&self.grad, &self.slots);
            let deferred = self.deferred.get_or_insert_with(|| DeferredZero::new(grad, slots));
            match deferred.begin_step(grad, slots) {
                Ok(()) => return,
                Err(e) => {
                    tracing::warn!("deferred gradient zeroing failed, zeroing every gradient from now on: {e:#}");
                    self.zero_eagerly();
                }
            }
        }
        tch::no_grad(|| {
            let _ = self.grad.zero_();
        });
    }

    /// After each backward: zeroes the deferred gradients that no GEMM wrote (see
    /// [`Self::zero_grads`]); nothing to do when none are deferred. Call it before anything
    /// reads the gradients (the norm, the reduction over ranks, the optimizer).
    pub fn settle_grads(&mut self) -> Result<()> {
        if let Some(d) = &mut self.deferred {
            d.settle()?;
        }
        Ok(())
    }

    /// Zeroes every gradient before every step from now on (no deferral). For a run whose
    /// optimizer step zeroes the gradients itself beside the next forward
    /// (`optim::PipelinedStep`): its GEMMs add (beta = 1) in every step, also in the first one
    /// after a resume, which zeroes here, so a resumed run runs the kernels of the
    /// uninterrupted one.
    pub fn zero_eagerly(&mut self) {
        self.may_defer = false;
        if let Some(mut d) = self.deferred.take() {
            if let Err(e) = d.settle() {
                tracing::warn!("deferred gradient zeroing: {e:#}");
            }
        }
    }

    /// How many slots the next step leaves to their GEMMs instead of zeroing them.
    pub fn deferred_slots(&self) -> usize {
        self.deferred.as_ref().map_or(0, |d| d.deferred_slots())
    }

    /// The named views of the parameters (for saving model weights under their keys).
    pub fn named(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.slots.iter().map(|s| (s.name.as_str(), &s.var))
    }
}

/// Offsets of consecutive slots of `numels` elements, each rounded up to a multiple of `align`.
fn aligned_offsets(numels: &[i64], align: i64) -> Vec<i64> {
    let a = align.max(1);
    let mut next = 0;
    numels
        .iter()
        .map(|n| {
            let offset = (next + a - 1) / a * a;
            next = offset + n;
            offset
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, Module};

    #[test]
    fn parameters_share_the_flat_buffer_and_grads_land_in_it() {
        let vs = nn::VarStore::new(Device::Cpu);
        let lin = nn::linear(vs.root() / "lin", 3, 2, Default::default());
        let vars: Vec<_> = vs.variables().into_iter().collect();
        let mut flat = FlatParams::adopt(vars, default_decay_rule).unwrap();
        assert_eq!(flat.param_count(), 8);
        assert_eq!(flat.used_len(), 8, "packed: no holes");
        assert_eq!(flat.decay_len, 6, "weight first, bias after");
        // An in-place update of the buffer changes the model.
        tch::no_grad(|| {
            let _ = flat.data.fill_(0.5);
        });
        let x = Tensor::ones([1, 3], (Kind::Float, Device::Cpu));
        let y = lin.forward(&x);
        assert!((y.double_value(&[0, 0]) - 2.0).abs() < 1e-6);
        // Gradients of two backwards accumulate into the flat gradient buffer.
        for _ in 0..2 {
            lin.forward(&x).sum(Kind::Float).backward();
            flat.bind_grads();
        }
        let g: Vec<f32> = Vec::try_from(&flat.grad).unwrap();
        assert_eq!(g, vec![2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0]);
        flat.zero_grads();
        lin.forward(&x).sum(Kind::Float).backward();
        flat.bind_grads();
        assert_eq!(flat.grad.sum(Kind::Float).double_value(&[]), 8.0);
    }

    #[test]
    fn training_slots_are_aligned_and_a_packed_buffer_moves_into_them() {
        let vs = nn::VarStore::new(Device::Cpu);
        let root = vs.root();
        let w = (&root / "a").var("weight", &[3, 5], nn::Init::Randn { mean: 0.0, stdev: 1.0 });
        let b1 = (&root / "a").var("bias", &[3], nn::Init::Const(2.0));
        let b2 = (&root / "b").var("bias", &[7], nn::Init::Const(3.0));
        let flat = FlatParams::adopt_padded(vs.variables().into_iter().collect(), default_decay_rule, 4, 8).unwrap();
        let offsets: Vec<(&str, i64)> = flat.slots.iter().map(|s| (s.name.as_str(), s.offset)).collect();
        assert_eq!(offsets, vec![("a.weight", 0), ("a.bias", 16), ("b.bias", 24)]);
        assert_eq!((flat.param_count(), flat.used_len(), flat.padded_len(), flat.decay_len), (25, 31, 32, 15));
        // The variables are views of their aligned slots, and the holes are zeros.
        assert_eq!(w.data_ptr(), flat.data.data_ptr());
        assert!(b1.allclose(&flat.data.narrow(0, 16, 3), 0.0, 0.0, false) && b2.allclose(&flat.data.narrow(0, 24, 7), 0.0, 0.0, false));
        assert_eq!(flat.data.narrow(0, 15, 1).double_value(&[0]), 0.0);
        assert_eq!(flat.data.narrow(0, 19, 5).abs().sum(Kind::Float).double_value(&[]), 0.0);
        // A buffer of the old packed layout (offsets 0, 15, 18) lands in the same slots.
        assert_eq!(flat.packed_offsets(), vec![0, 15, 18]);
        let packed = Tensor::arange(25, (Kind::Float, Device::Cpu));
        let moved = flat.from_packed(&packed).unwrap();
        assert_eq!(moved.size(), vec![31]);
        let at = |i: i64| moved.double_value(&[i]);
        assert_eq!((at(0), at(14), at(16), at(18), at(24), at(30)), (0.0, 14.0, 15.0, 17.0, 18.0, 24.0));
        assert_eq!(at(15) + at(19) + at(23), 0.0, "holes stay zero");
        assert!(flat.from_packed(&packed.narrow(0, 0, 20)).is_err());
    }
}
