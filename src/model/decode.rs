//! Greedy decode steps of fixed shape over a preallocated KV cache, replayed as CUDA graphs.
//!
//! At batch 1 a decode step of the paper-size model is a few hundred small kernels; launched one
//! by one through tch they cost milliseconds of host dispatch, while the GPU work (reading the
//! weights once) takes under one. A [`Decoder`] owns a [`KvCache`] and, for each kind of step it
//! is asked for (chunk length, attention, and a head, or embeddings in and hidden states out), a
//! [`DecodeStep`] whose shapes and buffers never change: positions and mask come from the cache's
//! device-side length, keys and values are written at device-side positions, and attention reads
//! the whole capacity with unfilled columns masked. On CUDA the first run of a step captures it
//! as a graph (after a warm-up run), and later runs replay it: one launch per step, and no host
//! round trip, since the greedy choice is made on the device and the next step's input ids come
//! out of the step itself.
//!
//! Graphs are bound to the decoder's cache buffers, so keep one decoder for many calls (reset
//! it in between) to pay the capture once. Elsewhere (CPU, builds without the shim,
//! `PWM_CUDA_GRAPHS=0`) the identical steps run eagerly, which is what the CPU tests check
//! against the uncached forward.
//!
//! Legend: T chunk length, V vocabulary.

use crate::runtime::cuda_graph::{CudaGraph, StreamMarker};
use crate::model::{ChunkAttention, KvCache, Phi};
use anyhow::{bail, Context, Result};
use tch::{Device, Kind, Tensor};
use tracing::warn;

/// What a step computes from its hidden states `[1, T, D]` (`[B, T, D]` in the batched planner):
/// always a greedy choice, on device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepHead {
    /// The next image frame's ids `[1, T]`: `sod`, the argmax over dynamic-code ids
    /// `codes_lo .. codes_lo + codes_n` at rows `1 .. T − 1`, `eod` (docs/MODEL.md §4: the output at
    /// a frame position predicts the same position of the next frame).
    NextFrame { sod: i64, eod: i64, codes_lo: i64, codes_n: i64 },
    /// The next token `[1, 1]`: the argmax over ids `lo .. lo + n` at the last row.
    NextToken { lo: i64, n: i64 },
}

impl StepHead {
    /// The head on hidden states `h_1TD` (also used on a prefill's last rows).
    pub fn apply(&self, model: &Phi, h_1TD: &Tensor) -> Result<Tensor> {
        let t = h_1TD.size()[1];
        match *self {
            StepHead::NextFrame { sod, eod, codes_lo, codes_n } => {
                if t < 3 {
                    bail!("a frame step needs at least 3 tokens (sod, codes, eod), got {t}");
                }
                let logits = model.lm_head_columns(&h_1TD.f_narrow(1, 1, t - 2)?, codes_lo, codes_n)?;
                let ids = logits.f_argmax(2, false)?.f_add_scalar(codes_lo)?;
                // Rows of a batch each get their sod / eod (the batched planner runs B > 1).
                let (dev, b) = (h_1TD.device(), h_1TD.size()[0]);
                let sod_t = Tensor::f_full([b, 1], sod, (Kind::Int64, dev))?;
                let eod_t = Tensor::f_full([b, 1], eod, (Kind::Int64, dev))?;
                Ok(Tensor::f_cat(&[&sod_t, &ids, &eod_t], 1)?)
            }
            StepHead::NextToken { lo, n } => model.greedy_ids(&h_1TD.f_narrow(1, t - 1, 1)?, lo, n),
        }
    }
}

/// What a step is fed and what it returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StepIo {
    /// Ids `[1, T]` in, the head's greedy output out.
    Ids(StepHead),
    /// Embeddings `[1, T, D]` in (slots already filled, e.g. the action queries), the
    /// final-LayerNorm hidden states `[1, T, D]` out.
    Embeds,
}

/// One kind of step: its static input, and its graph once captured.
struct DecodeStep {
    t: i64,
    attn: ChunkAttention,
    io: StepIo,
    /// Static input the step reads: ids `[1, T]` or embeddings `[1, T, D]`.
    input: Tensor,
    /// The captured graph and the output tensor it writes.
    graph: Option<(CudaGraph, Tensor)>,
    /// Capture failed once: run eagerly from then on.
    eager_only: bool,
}

/// Whether decode steps on `device` are captured as CUDA graphs: CUDA, a build with the shim,
/// and `PWM_CUDA_GRAPHS` not set to `0`.
pub fn graphs_enabled(device: Device) -> bool {
    device.is_cuda() && CudaGraph::available() && crate::runtime::env_switch("PWM_CUDA_GRAPHS", true)
}

/// A KV cache plus the decode steps run on it (module docs).
pub struct Decoder<'m> {
    model: &'m Phi,
    /// The cache; prefill with `model.prefill_batch(.., &mut decoder.cache)` (or
    /// `model.forward_embeds(.., Some(&mut decoder.cache))`).
    pub cache: KvCache,
    steps: Vec<DecodeStep>,
    use_graphs: bool,
    /// Steps run (eagerly or replayed) since the decoder was made.
    pub calls: usize,
}

impl<'m> Decoder<'m> {
    /// A decoder for batch 1 and up to `max_len` positions; graphs as [`graphs_enabled`] says.
    pub fn new(model: &'m Phi, max_len: i64) -> Result<Self> {
        let cache = KvCache::new(model.config(), 1, max_len, model.kind(), model.device())?;
        Ok(Self { model, cache, steps: Vec::new(), use_graphs: graphs_enabled(model.device()), calls: 0 })
    }

    /// The model the steps run.
    pub fn model(&self) -> &'m Phi {
        self.model
    }

    /// Whether the steps run so far are replayed as CUDA graphs (false once a capture failed
    /// and a step fell back to eager execution).
    pub fn uses_graphs(&self) -> bool {
        self.use_graphs && self.steps.iter().all(|s| !s.eager_only)
    }

    /// Forgets the cached positions (buffers and captured steps are kept).
    pub fn reset(&mut self) -> Result<()> {
        self.cache.reset()
    }

    /// Feeds `ids_1T` (int64 on the model's device) as one chunk at the end of the cache,
    /// attending as `attn`, commits it, and returns the head's greedy output (see [`StepHead`]).
    /// The returned tensor may be the step's static output: use it before the next step of the
    /// same kind (e.g. as its input ids) or copy it.
    pub fn step(&mut self, ids_1T: &Tensor, attn: ChunkAttention, head: StepHead) -> Result<Tensor> {
        let t = ids_1T.size().get(1).copied().unwrap_or(0);
        if ids_1T.size() != [1, t] {
            bail!("a decode step takes ids [1, T], got {:?}", ids_1T.size());
        }
        self.run_step(ids_1T, t, attn, StepIo::Ids(head))
    }

    /// Feeds embeddings `x_1TD` (in the model's kind, on its device) as one chunk, attending as
    /// `attn`, commits it, and returns the final-LayerNorm hidden states `[1, T, D]` (a static
    /// output, as in [`Self::step`]). For chunks whose embeddings are not plain token
    /// embeddings: the planner's action queries.
    pub fn step_embeds(&mut self, x_1TD: &Tensor, attn: ChunkAttention) -> Result<Tensor> {
        let s = x_1TD.size();
        let d = self.model.config().hidden_size;
        if s.len() != 3 || s[0] != 1 || s[2] != d {
            bail!("an embeddings decode step takes [1, T, {d}], got {s:?}");
        }
        self.run_step(&x_1TD.f_to_kind(self.model.kind())?, s[1], attn, StepIo::Embeds)
    }

    /// The step of kind (`t`, `attn`, `io`) on `input`: captured on its first run where graphs
    /// are on, replayed after.
    fn run_step(&mut self, input: &Tensor, t: i64, attn: ChunkAttention, io: StepIo) -> Result<Tensor> {
        self.cache.check_room(t)?;
        let device = self.model.device();
        let idx = match self.steps.iter().position(|s| s.t == t && s.attn == attn && s.io == io) {
            Some(i) => i,
            None => {
                let input = input.f_zeros_like()?;
                self.steps.push(DecodeStep { t, attn, io, input, graph: None, eager_only: !self.use_graphs });
                self.steps.len() - 1
            }
        };
        tch::no_grad(|| -> Result<Tensor> {
            let (model, cache) = (self.model, &mut self.cache);
            let step = &mut self.steps[idx];
            step.input.f_copy_(input)?;
            cache.sync_len_tensor()?;
            let run = |cache: &mut KvCache, input: &Tensor| -> Result<Tensor> {
                match io {
                    StepIo::Ids(head) => head.apply(model, &model.forward_fixed(&model.embed(input)?, cache, attn)?),
                    StepIo::Embeds => model.forward_fixed(input, cache, attn),
                }
            };
            if step.graph.is_none() && !step.eager_only {
                let static_input = step.input.shallow_clone();
                let mut out = None;
                let mut body = || -> Result<()> {
                    out = Some(run(&mut *cache, &static_input)?);
                    Ok(())
                };
                let ordinal = match device {
                    Device::Cuda(i) => i,
                    _ => 0,
                };
                // One warm-up run, then the capture; the warm-up computes this very step, and the
                // capture only records, so the replay below is the step's one real effect.
                match CudaGraph::capture(ordinal, 1, &mut body) {
                    Ok(g) => step.graph = Some((g, out.context("the captured step produced no output")?)),
                    Err(e) => {
                        warn!("decode step (T = {t}, {attn:?}, {io:?}) runs without a CUDA graph: {e:#}");
                        step.eager_only = true;
                    }
                }
            }
            let out = match &step.graph {
                Some((graph, out)) => {
                    graph.replay()?;
                    out.shallow_clone()
                }
                None => run(cache, &step.input)?,
            };
            cache.advance(t)?;
            self.calls += 1;
            Ok(out)
        })
    }
}

/// Reads step outputs (a token id `[1, 1]`) on the host without draining the device queue, so a
/// decode loop can launch the next step before it looks at the token (to stop at a stop
/// token): [`Self::start`] queues a non-blocking copy to the host (libtorch stages a
/// non-blocking device-to-host copy in pinned memory) and marks the stream, [`Self::finish`]
/// waits for that mark only. Reading with `int64_value` instead waits for every queued kernel,
/// leaving the GPU idle while the host launches the next step (about 0.4 ms a token at paper
/// size). Off CUDA (or without the shim) it reads at once.
pub struct TokenReadback {
    /// The CUDA device to mark, where markers exist.
    cuda: Option<usize>,
    pending: Option<(Tensor, StreamMarker)>,
    value: Option<i64>,
}

impl TokenReadback {
    /// A reader for tokens on `device`.
    pub fn new(device: Device) -> Self {
        let cuda = match device {
            Device::Cuda(i) if CudaGraph::available() => Some(i),
            _ => None,
        };
        Self { cuda, pending: None, value: None }
    }

    /// Queues the read of `tok_11`'s value; call before launching the work that overwrites it.
    pub fn start(&mut self, tok_11: &Tensor) -> Result<()> {
        match self.cuda {
            Some(device) => {
                let host = tok_11.f_to_device_(Device::Cpu, Kind::Int64, true, false)?;
                self.pending = Some((host, StreamMarker::record(device)?));
            }
            None => self.value = Some(tok_11.f_int64_value(&[0, 0])?),
        }
        Ok(())
    }

    /// The value queued by the last [`Self::start`], waiting for its copy only.
    pub fn finish(&mut self) -> Result<i64> {
        if let Some(v) = self.value.take() {
            return Ok(v);
        }
        let (host, marker) = self.pending.take().context("TokenReadback::finish without a start")?;
        marker.wait()?;
        Ok(host.f_int64_value(&[0, 0])?)
    }
}
