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

/// All trainable parameters of a model packed into one buffer; decayed parameters first, then
/// the rest, each part in name order, so the layout is deterministic and weight decay is a
/// single `narrow` of the buffer.
#[derive(Debug)]
pub struct FlatParams {
    pub slots: Vec<ParamSlot>,
    /// Flat parameters, in the model's dtype: [N + padding]. The padding (zeros, never a
    /// parameter) rounds the length up to a multiple of the data-parallel world size, so ZeRO-1
    /// shards are equal slices (see `dist::shard_range`).
    pub data: Tensor,
    /// Flat gradients, same dtype and layout: [N + padding].
    pub grad: Tensor,
    /// N: elements that belong to parameters.
    numel: i64,
    /// Elements `[0, decay_len)` are weight-decayed.
    pub decay_len: i64,
    grads_bound: bool,
}

/// The usual rule (nanoGPT, torchtitan): tensors of fewer than two dimensions (biases, norm
/// weights and biases) get no weight decay.
pub fn default_decay_rule(_name: &str, var: &Tensor) -> bool {
    var.dim() >= 2
}

impl FlatParams {
    /// Packs `vars` (name, variable) into a flat buffer. All must share dtype and device.
    pub fn adopt(vars: Vec<(String, Tensor)>, decay_rule: impl Fn(&str, &Tensor) -> bool) -> Result<Self> {
        Self::adopt_padded(vars, decay_rule, 1)
    }

    /// As [`Self::adopt`], with the buffers padded to a multiple of `multiple` elements.
    pub fn adopt_padded(mut vars: Vec<(String, Tensor)>, decay_rule: impl Fn(&str, &Tensor) -> bool, multiple: i64) -> Result<Self> {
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
        let numel: i64 = vars.iter().map(|(_, v)| v.numel() as i64).sum();
        let m = multiple.max(1);
        let total = (numel + m - 1) / m * m;
        let data = Tensor::zeros([total], (kind, device));
        let mut slots = Vec::with_capacity(vars.len());
        let mut offset = 0;
        let mut decay_len = 0;
        tch::no_grad(|| {
            for (name, mut var) in vars {
                let numel = var.numel() as i64;
                let shape = var.size();
                let decay = decay_rule(&name, &var);
                let mut view = data.narrow(0, offset, numel).view(shape.as_slice());
                view.copy_(&var);
                var.set_data(&view);
                if decay {
                    decay_len += numel;
                }
                slots.push(ParamSlot { name, offset, numel, shape, decay, var });
                offset += numel;
            }
        });
        let grad = Tensor::zeros([total], (kind, device));
        Ok(Self { slots, data, grad, numel, decay_len, grads_bound: false })
    }

    /// Number of trainable elements (without the padding).
    pub fn numel(&self) -> i64 {
        self.numel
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

    /// Zeroes every gradient at once (one kernel over the flat buffer).
    pub fn zero_grads(&mut self) {
        tch::no_grad(|| {
            let _ = self.grad.zero_();
        });
    }

    /// The named views of the parameters (for saving model weights under their keys).
    pub fn named(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.slots.iter().map(|s| (s.name.as_str(), &s.var))
    }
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
        assert_eq!(flat.numel(), 8);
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
}
