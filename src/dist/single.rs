//! The single-process communicator: the debug mode with no launcher.

use super::tensor_io::check_chunked;
use super::Communicator;
use anyhow::{Context, Result};
use tch::Tensor;

/// One process, no launcher: every collective is the identity (reduce-scatter and all-gather
/// copy their input to their output, as they would with one rank).
#[derive(Debug, Default)]
pub struct SingleProcess;

/// `output` ← `input`, element for element, whatever the shapes (the counts were checked).
fn copy_flat(op: &str, input: &Tensor, output: &mut Tensor) -> Result<()> {
    let src = input.f_reshape([-1]).and_then(|x| x.f_view_as(output)).with_context(|| format!("{op}: cannot view the input as the output"))?;
    output.f_copy_(&src).with_context(|| format!("{op}: copy failed"))?;
    Ok(())
}

impl Communicator for SingleProcess {
    fn rank(&self) -> usize {
        0
    }
    fn world_size(&self) -> usize {
        1
    }
    fn local_rank(&self) -> usize {
        0
    }
    fn barrier(&self) -> Result<()> {
        Ok(())
    }
    fn all_reduce_sum(&self, _t: &mut Tensor) -> Result<()> {
        Ok(())
    }
    fn reduce_scatter_sum(&self, input: &Tensor, output: &mut Tensor) -> Result<()> {
        check_chunked("reduce_scatter", input, output, 1)?;
        copy_flat("reduce_scatter", input, output)
    }
    fn all_gather(&self, input: &Tensor, output: &mut Tensor) -> Result<()> {
        check_chunked("all_gather", output, input, 1)?;
        copy_flat("all_gather", input, output)
    }
    fn broadcast(&self, _t: &mut Tensor, _root: usize) -> Result<()> {
        Ok(())
    }
    fn all_reduce_f64(&self, x: &[f64]) -> Result<Vec<f64>> {
        Ok(x.to_vec())
    }
    fn all_gather_bytes(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>> {
        Ok(vec![bytes.to_vec()])
    }
    fn backend(&self) -> &'static str {
        "single"
    }
}
