//! Weight packing for inference models: variables that one input feeds (a block's q, k, v and
//! fc1 projections all read the block's normalised input) re-pointed into one buffer, stacked
//! along dim 0, so the layer runs them as one GEMM. At batch 1 a decode step reads every weight
//! once either way; one launch over 58 MB streams at a higher bandwidth than four over 8 to
//! 33 MB, and saves the launches (docs/ATTENTION.md, "Decode attention"). Projections whose
//! outputs are summed (a block's attention `dense` and the MLP's `fc2` both add into the
//! residual stream) go side by side along dim 1 instead ([`place_side_by_side`]): one GEMM over
//! their concatenated inputs computes the sum.
//!
//! The variables keep their names and values, and every write through them reaches the packed
//! buffer (they become views of it with `set_data`, which shallow clones see). Callers check
//! [`stacked`] at each forward, so anything that re-points the variables later simply returns
//! the layer to separate GEMMs. Packing refuses variables that are views into a larger buffer,
//! such as an optimizer's flat parameter buffer: moving them out would leave the optimizer
//! updating a copy.

use crate::model::layers::Linear;
use anyhow::{bail, Result};
use tch::Tensor;

/// The weights and the biases of `linears`, each [`stacked`]: one `[ΣO, I]` weight and one
/// `[ΣO]` bias, where both lie that way.
pub fn stacked_linears(linears: &[&Linear]) -> Option<(Tensor, Tensor)> {
    let weights: Vec<&Tensor> = linears.iter().map(|l| &l.weight).collect();
    let biases: Vec<&Tensor> = linears.iter().map(|l| &l.bias).collect();
    Some((stacked(&weights)?, stacked(&biases)?))
}

/// [`stacked_linears`] where the one GEMM may run: no gradient is being recorded (with autograd
/// on, a stacked view would route every gradient to the first variable alone, so the separate
/// GEMMs run instead).
///
/// The test is grad mode and the variables' own flags, not the stacked view's: `as_strided` of
/// a variable that requires a gradient reports `requires_grad` even under `no_grad`, so
/// filtering on the view (from `682f4a6` until `f7b3f9c`) turned the packing off everywhere.
pub fn for_inference(linears: &[&Linear]) -> Option<(Tensor, Tensor)> {
    if records_gradients(linears) {
        return None;
    }
    stacked_linears(linears)
}

/// The weights of `linears` [`side_by_side`] (`[O, ΣI]`), where the one GEMM may run: as in
/// [`for_inference`]. The biases stay apart (the caller adds them).
pub fn side_by_side_for_inference(linears: &[&Linear]) -> Option<Tensor> {
    if records_gradients(linears) {
        return None;
    }
    let weights: Vec<&Tensor> = linears.iter().map(|l| &l.weight).collect();
    side_by_side(&weights)
}

/// Whether autograd would record a GEMM of `linears` now: grad mode is on and one of their
/// variables requires a gradient.
fn records_gradients(linears: &[&Linear]) -> bool {
    crate::runtime::grad_mode_enabled() && linears.iter().any(|l| l.weight.requires_grad() || l.bias.requires_grad())
}

/// One tensor viewing `parts` stacked along dim 0, when they are contiguous, of one kind,
/// device and trailing shape, and each starts where the previous one ends in the same storage.
pub fn stacked(parts: &[&Tensor]) -> Option<Tensor> {
    let first = *parts.first()?;
    let (size, kind, device) = (first.size(), first.kind(), first.device());
    if size.is_empty() {
        return None;
    }
    let mut next = first.data_ptr() as usize;
    let mut rows = 0;
    for t in parts {
        let s = t.size();
        if !t.is_contiguous() || s.len() != size.len() || s[1..] != size[1..] || t.kind() != kind || t.device() != device {
            return None;
        }
        if t.data_ptr() as usize != next {
            return None;
        }
        next += t.numel() * kind.elt_size_in_bytes();
        rows += s[0];
    }
    // Adjacent addresses may still be separate allocations of one caching-allocator segment:
    // the view below then runs past the first one's storage, which `as_strided` refuses (None).
    let mut whole = size.clone();
    whole[0] = rows;
    let mut strides = first.stride();
    strides[0] = size[1..].iter().product::<i64>().max(1);
    first.f_as_strided(whole, strides, None).ok()
}

/// Re-points `parts` into one new buffer, stacked along dim 0 in the order given, values
/// unchanged (no-op when they already are). `names` name the parts in errors, `owner` the
/// layer they belong to. Call it outside any optimizer: parts that are views into a larger
/// buffer are refused.
pub fn stack_in_one_buffer(parts: &[&Tensor], names: &[&str], owner: &str) -> Result<()> {
    repoint_into_one_buffer(parts, names, owner, 0, stacked)
}

/// One `[O, ΣI]` tensor viewing the 2-D `parts` (`[O, I_k]` each) side by side along dim 1,
/// when they share a kind, device and height, each part's rows lie `ΣI` elements apart with
/// unit column stride, and each part starts where the previous one's first row ends.
pub fn side_by_side(parts: &[&Tensor]) -> Option<Tensor> {
    let first = *parts.first()?;
    let (size, kind, device) = (first.size(), first.kind(), first.device());
    if size.len() != 2 {
        return None;
    }
    let width: i64 = parts.iter().map(|t| t.size().get(1).copied().unwrap_or(0)).sum();
    let mut next = first.data_ptr() as usize;
    for t in parts {
        let s = t.size();
        if s.len() != 2 || s[0] != size[0] || t.kind() != kind || t.device() != device {
            return None;
        }
        // A single row's row stride is free; otherwise the rows must be `width` apart.
        if t.data_ptr() as usize != next || t.stride()[1] != 1 || (s[0] > 1 && t.stride()[0] != width) {
            return None;
        }
        next += s[1] as usize * kind.elt_size_in_bytes();
    }
    first.f_as_strided([size[0], width], [width, 1], None).ok()
}

/// Re-points the 2-D `parts` into one new `[O, ΣI]` buffer, side by side along dim 1 in the
/// order given, values unchanged (no-op when they already are): each part becomes a column
/// block of it (rows `ΣI` apart). Refuses parts that are views into a larger buffer, as
/// [`stack_in_one_buffer`] does.
pub fn place_side_by_side(parts: &[&Tensor], names: &[&str], owner: &str) -> Result<()> {
    repoint_into_one_buffer(parts, names, owner, 1, side_by_side)
}

/// The re-pointing of [`stack_in_one_buffer`] and [`place_side_by_side`]: `parts` concatenated
/// along `dim` into one buffer, each re-pointed to its slice of it, unless `one_view` already
/// sees them as one tensor; afterwards it must.
fn repoint_into_one_buffer(parts: &[&Tensor], names: &[&str], owner: &str, dim: i64, one_view: fn(&[&Tensor]) -> Option<Tensor>) -> Result<()> {
    if one_view(parts).is_some() {
        return Ok(());
    }
    for (name, t) in names.iter().zip(parts) {
        if !spans_its_storage(t) {
            bail!("{owner}: {name} is a view into a larger buffer (an optimizer's flat buffer?); pack weights only on an inference model");
        }
    }
    tch::no_grad(|| -> Result<()> {
        let buffer = Tensor::f_cat(parts, dim)?;
        let mut start = 0;
        for t in parts {
            let len = t.size()[dim as usize];
            t.shallow_clone().set_data(&buffer.f_narrow(dim, start, len)?);
            start += len;
        }
        Ok(())
    })?;
    if one_view(parts).is_none() {
        bail!("{owner}: packing {} into one buffer did not take", names.join(", "));
    }
    Ok(())
}

/// Whether `t` is its storage's only content: it starts at the storage's first element and the
/// storage holds nothing past its end. (tch has no storage accessors; a view at storage offset
/// 0 gives the storage's base address, and `as_strided` refuses views past the storage's end.)
fn spans_its_storage(t: &Tensor) -> bool {
    let Ok(base) = t.f_as_strided([1], [1], Some(0)) else { return false };
    let n = t.numel() as i64;
    t.is_contiguous() && base.data_ptr() == t.data_ptr() && t.f_as_strided([n + 1], [1], Some(0)).is_err()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn parts_of_different_heights_stack_into_one_view_and_stay_writable() {
        let a = Tensor::randn([2, 3], (Kind::Float, Device::Cpu));
        let b = Tensor::randn([4, 3], (Kind::Float, Device::Cpu));
        let (a0, b0) = (a.copy(), b.copy());
        assert!(stacked(&[&a, &b]).is_none(), "two allocations are not one view");
        stack_in_one_buffer(&[&a, &b], &["a", "b"], "test").unwrap();
        let whole = stacked(&[&a, &b]).unwrap();
        assert_eq!(whole.size(), [6, 3]);
        assert!(whole.equal(&Tensor::cat(&[&a0, &b0], 0)), "values unchanged");
        let _ = b.shallow_clone().fill_(7.0);
        assert_eq!(whole.double_value(&[5, 2]), 7.0, "writes through a part reach the buffer");
        // Idempotent, and a trailing-shape mismatch is never one view.
        stack_in_one_buffer(&[&a, &b], &["a", "b"], "test").unwrap();
        let c = Tensor::zeros([2, 4], (Kind::Float, Device::Cpu));
        assert!(stacked(&[&a, &c]).is_none());
    }

    #[test]
    fn parts_of_different_widths_go_side_by_side_and_one_gemm_sums_their_products() {
        let a = Tensor::randn([3, 2], (Kind::Float, Device::Cpu));
        let b = Tensor::randn([3, 5], (Kind::Float, Device::Cpu));
        let (a0, b0) = (a.copy(), b.copy());
        assert!(side_by_side(&[&a, &b]).is_none(), "two allocations are not one view");
        place_side_by_side(&[&a, &b], &["a", "b"], "test").unwrap();
        let whole = side_by_side(&[&a, &b]).unwrap();
        assert_eq!((whole.size(), whole.stride()), (vec![3, 7], vec![7, 1]));
        assert!(whole.equal(&Tensor::cat(&[&a0, &b0], 1)), "values unchanged");
        assert!(a.equal(&a0) && b.equal(&b0), "each part still reads its own values");
        // [x | y] @ [a | b]^T = x @ a^T + y @ b^T: what the block's output GEMM relies on.
        let (x, y) = (Tensor::randn([4, 2], (Kind::Float, Device::Cpu)), Tensor::randn([4, 5], (Kind::Float, Device::Cpu)));
        let sum = x.matmul(&a0.tr()) + y.matmul(&b0.tr());
        let one = Tensor::cat(&[&x, &y], 1).matmul(&whole.tr());
        assert!((one - sum).abs().max().double_value(&[]) < 1e-5);
        let _ = b.shallow_clone().fill_(7.0);
        assert_eq!(whole.double_value(&[2, 6]), 7.0, "writes through a part reach the buffer");
        assert_eq!(whole.double_value(&[2, 1]), a0.double_value(&[2, 1]), "and only its columns");
        place_side_by_side(&[&a, &b], &["a", "b"], "test").unwrap(); // idempotent
        let c = Tensor::zeros([2, 4], (Kind::Float, Device::Cpu));
        assert!(side_by_side(&[&a, &c]).is_none(), "a height mismatch is never one view");
        let flat = Tensor::zeros([20], (Kind::Float, Device::Cpu));
        let inside = flat.narrow(0, 0, 6).view([3, 2]);
        let err = format!("{:#}", place_side_by_side(&[&b0, &inside], &["first", "second"], "layer 2").unwrap_err());
        assert!(err.contains("layer 2") && err.contains("second"), "{err}");
    }

    #[test]
    fn views_into_a_larger_buffer_are_refused_by_name() {
        let flat = Tensor::zeros([10], (Kind::Float, Device::Cpu));
        let a = flat.narrow(0, 0, 4).view([2, 2]);
        let b = Tensor::zeros([2, 2], (Kind::Float, Device::Cpu));
        let err = format!("{:#}", stack_in_one_buffer(&[&b, &a], &["first", "second"], "layer 3").unwrap_err());
        assert!(err.contains("layer 3") && err.contains("second") && err.contains("flat buffer"), "{err}");
    }
}
