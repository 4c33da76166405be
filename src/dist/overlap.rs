//! Gradient reduction overlapped with backward: a bucket of the flat gradient is all-reduced as
//! soon as every parameter it holds has its gradient, while backward goes on with the layers
//! below (`dist.overlap_grad_reduce`).
//!
//! The buckets are those of [`super::buckets::all_reduce_buckets`], reduced by the same call, so
//! the result is bit-identical to reducing after backward; only the moment differs.
//!
//! Collectives are matched by order, so every rank must launch the buckets in the same order
//! even where readiness differs (a parameter that gets no gradient on one rank's batch, thread
//! timing). The rule: bucket `order[k]` is launched only after `order[0..k]`, and only once it
//! is ready; whatever is left when backward ends is reduced then, in the same order. The order
//! starts as bucket-index order for the first pass (which reduces everything after backward)
//! and is then set, once, to the order in which the buckets became ready on rank 0 in that
//! pass, so from the second pass on the launches follow backward (the flat layout sorts
//! parameters by name, which backward does not follow).
//!
//! The launches are deferred ([`Communicator::all_reduce_sum_deferred`]): with NCCL they run on
//! a communication stream beside backward's kernels instead of queueing between them, and
//! [`Pass::finish`] orders the optimizer after them.

use super::buckets::{bucket_ranges, flat_view, reduce_bucket};
use super::Communicator;
use anyhow::{bail, Result};
use std::ops::Range;
use tch::Tensor;

/// Which parameters each bucket holds.
#[derive(Debug, Clone)]
pub struct BucketPlan {
    ranges: Vec<Range<usize>>,
    /// Per parameter: the buckets its span overlaps.
    buckets_of_param: Vec<Vec<usize>>,
    /// Per bucket: how many parameters overlap it.
    params_in_bucket: Vec<usize>,
}

impl BucketPlan {
    /// Buckets of `bucket_bytes` over a flat buffer of `len` elements of `elt_size` bytes, and
    /// the parameters at `spans` (element ranges of the buffer; padding belongs to none).
    pub fn new(len: usize, elt_size: usize, bucket_bytes: usize, spans: &[Range<usize>]) -> Result<Self> {
        let ranges = bucket_ranges(len, elt_size, bucket_bytes);
        let per = (bucket_bytes / elt_size.max(1)).max(1);
        let mut params_in_bucket = vec![0; ranges.len()];
        let mut buckets_of_param = Vec::with_capacity(spans.len());
        for (i, s) in spans.iter().enumerate() {
            if s.end > len || s.start > s.end {
                bail!("parameter {i} spans {s:?}, outside the flat buffer of {len} elements");
            }
            let touched: Vec<usize> = if s.is_empty() { Vec::new() } else { (s.start / per..=(s.end - 1) / per).collect() };
            for &b in &touched {
                params_in_bucket[b] += 1;
            }
            buckets_of_param.push(touched);
        }
        Ok(Self { ranges, buckets_of_param, params_in_bucket })
    }

    pub fn buckets(&self) -> usize {
        self.ranges.len()
    }
}

/// The bucket plan and the launch order all ranks agreed on.
#[derive(Debug)]
pub struct OverlapReducer {
    plan: BucketPlan,
    order: Vec<usize>,
    /// Whether `order` is the agreed backward order (else bucket-index order, first pass).
    settled: bool,
    /// Passes finished.
    passes: u64,
}

/// What one pass did.
#[derive(Debug, Clone, PartialEq)]
pub struct PassReport {
    /// Buckets reduced while backward was still running.
    pub during_backward: usize,
    pub buckets: usize,
}

impl OverlapReducer {
    pub fn new(plan: BucketPlan) -> Self {
        let order = (0..plan.buckets()).collect();
        Self { plan, order, settled: false, passes: 0 }
    }

    /// Starts the reduction of one backward pass over the 1-D flat gradient `flat_grad`. Feed
    /// it [`Pass::param_ready`] from the gradient hooks, then call [`Pass::finish`].
    pub fn pass<'r>(&'r self, comm: &'r dyn Communicator, flat_grad: &Tensor) -> Result<Pass<'r>> {
        let flat1 = flat_view("all_reduce", flat_grad)?;
        let pending = self.plan.params_in_bucket.clone();
        // A bucket that holds no parameter (padding only) is ready from the start.
        let completion: Vec<usize> = (0..pending.len()).filter(|&b| pending[b] == 0).collect();
        let mut ready = vec![false; pending.len()];
        for &b in &completion {
            ready[b] = true;
        }
        Ok(Pass { reducer: self, comm, flat1, pending, ready, completion, next: 0, during_backward: 0, error: None })
    }

    /// After each pass, with its readiness order. After the first one, adopts rank 0's
    /// readiness order of that pass (buckets that never became ready go last, in index order):
    /// a collective then, which every rank reaches at the same pass.
    pub fn after_pass(&mut self, comm: &dyn Communicator, completion: &[usize]) -> Result<()> {
        self.passes += 1;
        if self.settled {
            return Ok(());
        }
        let mine: Vec<u8> = completion.iter().flat_map(|&b| (b as u32).to_le_bytes()).collect();
        let all = comm.all_gather_bytes(&mine)?;
        let rank0: Vec<usize> = all[0].chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as usize).collect();
        self.order = launch_order(&rank0, self.plan.buckets())?;
        self.settled = true;
        Ok(())
    }

    /// Buckets of the plan.
    pub fn buckets(&self) -> usize {
        self.plan.buckets()
    }

    /// Passes finished so far.
    pub fn passes(&self) -> u64 {
        self.passes
    }
}

/// `observed` (bucket ids in readiness order, possibly incomplete) completed to a permutation
/// of `0..buckets`.
fn launch_order(observed: &[usize], buckets: usize) -> Result<Vec<usize>> {
    let mut seen = vec![false; buckets];
    let mut order = Vec::with_capacity(buckets);
    for &b in observed {
        if b >= buckets || seen[b] {
            bail!("gradient bucket order from rank 0 is corrupt: bucket {b} of {buckets} (repeated or out of range)");
        }
        seen[b] = true;
        order.push(b);
    }
    order.extend((0..buckets).filter(|&b| !seen[b]));
    Ok(order)
}

/// One backward pass's reduction in progress.
pub struct Pass<'r> {
    reducer: &'r OverlapReducer,
    comm: &'r dyn Communicator,
    flat1: Tensor,
    pending: Vec<usize>,
    ready: Vec<bool>,
    /// Buckets in the order they became ready.
    completion: Vec<usize>,
    /// Launches done: `order[..next]`.
    next: usize,
    during_backward: usize,
    error: Option<anyhow::Error>,
}

impl Pass<'_> {
    /// Parameter `index` (of the plan's spans) has its gradient for this pass.
    pub fn param_ready(&mut self, index: usize) {
        if self.error.is_some() {
            return;
        }
        let Some(buckets) = self.reducer.plan.buckets_of_param.get(index) else {
            self.error = Some(anyhow::anyhow!("gradient hook for parameter {index}, which the bucket plan does not have"));
            return;
        };
        for &b in buckets {
            self.pending[b] -= 1;
            if self.pending[b] == 0 {
                self.ready[b] = true;
                self.completion.push(b);
            }
        }
        // Launch only on the agreed order: the first pass reduces after backward.
        if self.reducer.settled {
            if let Err(e) = self.launch(false) {
                self.error = Some(e);
            }
        }
    }

    /// Launches the buckets whose turn it is (all of them when `all`).
    fn launch(&mut self, all: bool) -> Result<()> {
        let (plan, order) = (&self.reducer.plan, &self.reducer.order);
        while self.next < order.len() && (all || self.ready[order[self.next]]) {
            let b = order[self.next];
            reduce_bucket(self.comm, &self.flat1, b, &plan.ranges[b], plan.buckets(), true)?;
            if !all {
                self.during_backward += 1;
            }
            self.next += 1;
        }
        Ok(())
    }

    /// After backward: reduces what is left, in order. Returns the readiness order of this
    /// pass (for [`OverlapReducer::after_pass`]) and what was overlapped.
    pub fn finish(mut self) -> Result<(Vec<usize>, PassReport)> {
        if let Some(e) = self.error.take() {
            return Err(e.context("reducing gradients during backward"));
        }
        self.launch(true)?;
        // The optimizer's kernels read the sums: order them after the communication stream.
        self.comm.wait_deferred()?;
        let report = PassReport { during_backward: self.during_backward, buckets: self.reducer.plan.buckets() };
        Ok((self.completion, report))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dist::SingleProcess;
    use tch::{Device, Kind};

    #[test]
    fn the_plan_maps_parameters_to_the_buckets_they_overlap() {
        // 10 elements, buckets of 4: [0,4) [4,8) [8,10); parameters [0,3) [3,9) and padding [9,10).
        let plan = BucketPlan::new(10, 1, 4, &[0..3, 3..9]).unwrap();
        assert_eq!(plan.buckets(), 3);
        assert_eq!(plan.buckets_of_param, vec![vec![0], vec![0, 1, 2]]);
        assert_eq!(plan.params_in_bucket, vec![2, 1, 1]);
        assert!(BucketPlan::new(10, 1, 4, &[0..11]).unwrap_err().to_string().contains("outside the flat buffer"));
    }

    #[test]
    fn launches_follow_the_settled_order_and_wait_for_their_turn() {
        // Buckets [0,2) [2,4) [4,6); parameter i spans bucket i.
        let plan = BucketPlan::new(6, 1, 2, &[0..2, 2..4, 4..6]).unwrap();
        let mut r = OverlapReducer::new(plan);
        let comm = SingleProcess;
        let g = Tensor::zeros([6], (Kind::Float, Device::Cpu));
        // First pass: nothing during backward; readiness 2, 0, 1 recorded.
        let mut p = r.pass(&comm, &g).unwrap();
        for i in [2, 0, 1] {
            p.param_ready(i);
        }
        assert_eq!(p.during_backward, 0);
        let (seen, report) = p.finish().unwrap();
        assert_eq!((seen.clone(), report.during_backward), (vec![2, 0, 1], 0));
        r.after_pass(&comm, &seen).unwrap();
        assert_eq!(r.order, vec![2, 0, 1]);
        // Later pass: 0 is ready first but waits for 2; 2 releases 2 and 0; 1 never comes.
        let mut p = r.pass(&comm, &g).unwrap();
        p.param_ready(0);
        assert_eq!(p.next, 0);
        p.param_ready(2);
        assert_eq!(p.next, 2);
        let (_, report) = p.finish().unwrap();
        assert_eq!(report, PassReport { during_backward: 2, buckets: 3 });
    }

    #[test]
    fn an_incomplete_or_bad_order_is_completed_or_refused() {
        assert_eq!(launch_order(&[3, 1], 4).unwrap(), vec![3, 1, 0, 2]);
        assert!(launch_order(&[1, 1], 4).is_err());
        assert!(launch_order(&[7], 4).is_err());
    }
}
