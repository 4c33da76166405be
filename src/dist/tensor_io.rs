//! Argument checks and buffer staging shared by the back-ends.
//!
//! A back-end works on a contiguous buffer of a kind it reduces natively on its own device. A
//! tensor that already is one is used in place (zero-copy); any other is staged: copied into such
//! a buffer, and for outputs copied back afterwards (`copy_` converts kind, device and strides).

// The host-memory helpers (`host_kind`, `host_slice*`, `finish_from`) serve the MPI back-end,
// which a build without the `mpi` feature leaves out.
#![cfg_attr(not(feature = "mpi"), allow(dead_code))]

use anyhow::{bail, ensure, Context, Result};
use tch::{Device, Kind, Tensor};

/// A buffer a back-end can hand to its library, standing for a caller's tensor.
pub(crate) struct Staged {
    /// Contiguous, on the back-end's device, of the back-end's kind.
    pub buf: Tensor,
    /// `buf` is the caller's tensor itself (a shallow clone sharing its storage).
    aliased: bool,
}

impl Staged {
    /// Stages `t` on `device` as `kind` (a no-op when it already is a contiguous tensor there).
    pub fn new(op: &str, t: &Tensor, device: Device, kind: Kind) -> Result<Staged> {
        if t.device() == device && t.kind() == kind && t.is_contiguous() {
            return Ok(Staged { buf: t.shallow_clone(), aliased: true });
        }
        // Each step below copies when it changes anything, so `buf` never aliases `t` here.
        let buf = t
            .f_to_device(device)
            .and_then(|x| x.f_to_kind(kind))
            .and_then(|x| x.f_contiguous())
            .with_context(|| format!("{op}: cannot stage a {:?} tensor on {:?} as {kind:?} on {device:?}", t.kind(), t.device()))?;
        Ok(Staged { buf, aliased: false })
    }

    /// Writes `result` (a separate buffer holding the outcome for `buf`) into `t`.
    pub fn finish_from(self, op: &str, t: &mut Tensor, result: &Tensor) -> Result<()> {
        t.f_copy_(result).with_context(|| format!("{op}: cannot copy the result back into the {:?} tensor on {:?}", t.kind(), t.device()))?;
        Ok(())
    }

    /// Writes the result back into `t` when `buf` was a copy.
    pub fn finish(self, op: &str, t: &mut Tensor) -> Result<()> {
        if !self.aliased {
            t.f_copy_(&self.buf).with_context(|| format!("{op}: cannot copy the result back into the {:?} tensor on {:?}", t.kind(), t.device()))?;
        }
        Ok(())
    }
}

/// Checks the element counts of a chunked collective: `big` has `world` times the elements of
/// `small`; both have the same kind and (when both are contiguous on one device) do not overlap.
pub(crate) fn check_chunked(op: &str, big: &Tensor, small: &Tensor, world: usize) -> Result<()> {
    let (nb, ns) = (big.numel(), small.numel());
    ensure!(
        nb == ns * world,
        "{op}: the full buffer has {nb} elements but the shard has {ns}; with world size {world} it must have {}",
        ns * world
    );
    ensure!(big.kind() == small.kind(), "{op}: input and output kinds differ ({:?} vs {:?})", big.kind(), small.kind());
    if big.device() == small.device() && big.is_contiguous() && small.is_contiguous() && nb > 0 && ns > 0 {
        let elt = big.kind().elt_size_in_bytes();
        let (b0, s0) = (big.data_ptr() as usize, small.data_ptr() as usize);
        let (b1, s1) = (b0 + nb * elt, s0 + ns * elt);
        ensure!(b1 <= s0 || s1 <= b0, "{op}: input and output overlap in memory; pass separate buffers (see dist::all_gather_flat for the in-place case)");
    }
    Ok(())
}

/// The kind MPI reduces for a tensor of kind `k`: f32, f64 and i64 natively; bf16 and f16
/// through f32 (sums are then rounded once, at the end, not once per rank).
pub(crate) fn host_kind(op: &str, k: Kind) -> Result<Kind> {
    match k {
        Kind::Float | Kind::Double | Kind::Int64 => Ok(k),
        Kind::BFloat16 | Kind::Half => Ok(Kind::Float),
        other => bail!("{op}: tensors of kind {other:?} are not supported (f32, f64, i64, bf16, f16)"),
    }
}

/// `t`'s elements as a slice, for a contiguous CPU tensor whose element type is `T`.
///
/// Zero-copy is safe here because: the tensor is checked to be contiguous, on the CPU and of
/// element type `T`, so `data_ptr` points at `numel` initialised `T`s inside its storage; the
/// `&Tensor` keeps that storage alive for the slice's lifetime; libtorch CPU kernels are
/// synchronous, so no kernel is still writing it; and the slice lives only across one blocking
/// library call on this thread (no other thread touches tensors: the watchdog never does).
pub(crate) fn host_slice<'a, T: tch::kind::Element>(op: &str, t: &'a Tensor) -> Result<&'a [T]> {
    check_host::<T>(op, t)?;
    if t.numel() == 0 {
        return Ok(&[]);
    }
    // SAFETY: see above.
    Ok(unsafe { std::slice::from_raw_parts(t.data_ptr() as *const T, t.numel()) })
}

/// Mutable counterpart of [`host_slice`]; the `&mut Tensor` makes this the only Rust handle
/// writing through the slice (views of the same storage are not read until the call returns).
pub(crate) fn host_slice_mut<'a, T: tch::kind::Element>(op: &str, t: &'a mut Tensor) -> Result<&'a mut [T]> {
    check_host::<T>(op, t)?;
    if t.numel() == 0 {
        return Ok(&mut []);
    }
    // SAFETY: see `host_slice`.
    Ok(unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut T, t.numel()) })
}

fn check_host<T: tch::kind::Element>(op: &str, t: &Tensor) -> Result<()> {
    ensure!(
        t.device() == Device::Cpu && t.is_contiguous() && t.kind() == T::KIND,
        "{op}: internal error: expected a contiguous CPU {:?} tensor, got {:?} on {:?} (contiguous: {})",
        T::KIND,
        t.kind(),
        t.device(),
        t.is_contiguous()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn staging_aliases_only_ready_tensors() -> Result<()> {
        let t = Tensor::from_slice(&[1.0f32, 2.0, 3.0]);
        let s = Staged::new("t", &t, Device::Cpu, Kind::Float)?;
        assert!(s.aliased && s.buf.data_ptr() == t.data_ptr());
        let _ = s.buf.shallow_clone().fill_(7.0);
        assert_eq!(Vec::<f32>::try_from(&t)?, vec![7.0; 3]);

        let mut h = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).to_kind(Kind::BFloat16);
        let s = Staged::new("t", &h, Device::Cpu, Kind::Float)?;
        assert!(!s.aliased && s.buf.kind() == Kind::Float);
        let _ = s.buf.shallow_clone().g_mul_scalar_(2.0);
        s.finish("t", &mut h)?;
        assert_eq!(Vec::<f32>::try_from(&h.to_kind(Kind::Float))?, vec![2.0, 4.0, 6.0, 8.0]);

        // A non-contiguous view is staged and written back through the view.
        let base = Tensor::zeros([2, 3], (Kind::Float, Device::Cpu));
        let mut col = base.narrow(1, 1, 1);
        let s = Staged::new("t", &col, Device::Cpu, Kind::Float)?;
        assert!(!s.aliased);
        let _ = s.buf.shallow_clone().fill_(5.0);
        s.finish("t", &mut col)?;
        assert_eq!(Vec::<f32>::try_from(&base.view([-1]))?, vec![0.0, 5.0, 0.0, 0.0, 5.0, 0.0]);
        Ok(())
    }

    #[test]
    fn chunk_checks_name_the_problem() {
        let big = Tensor::zeros([8], (Kind::Float, Device::Cpu));
        let small = Tensor::zeros([3], (Kind::Float, Device::Cpu));
        let e = check_chunked("reduce_scatter", &big, &small, 2).unwrap_err().to_string();
        assert!(e.contains("must have 6"), "{e}");
        let alias = big.narrow(0, 4, 4);
        let e = check_chunked("all_gather", &big, &alias, 2).unwrap_err().to_string();
        assert!(e.contains("overlap"), "{e}");
        let other = Tensor::zeros([4], (Kind::Double, Device::Cpu));
        assert!(check_chunked("all_gather", &big, &other, 2).unwrap_err().to_string().contains("kinds differ"));
        assert!(check_chunked("all_gather", &big, &Tensor::zeros([4], (Kind::Float, Device::Cpu)), 2).is_ok());
        assert!(host_kind("x", Kind::Bool).is_err());
        assert_eq!(host_kind("x", Kind::BFloat16).unwrap(), Kind::Float);
    }
}
