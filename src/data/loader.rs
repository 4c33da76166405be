//! A prefetching, resumable batch loader for one data stream.
//!
//! Batches are a pure function of the stream position (see [`super::sampler`]), so prefetching
//! is only computing the next positions early on a background thread; restoring a position
//! drops whatever was prefetched and restarts from there. The time the training loop spends
//! blocked waiting for a batch is reported as data-wait time.

use super::sampler::{EpochSampler, StreamPosition};
use anyhow::{anyhow, Result};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

/// Produces sample `index` of a dataset at global stream position `pos` (the position lets a
/// sample vary between epochs, e.g. a random clip window, while staying deterministic).
pub type SampleFn<T> = Arc<dyn Fn(u64, u64) -> Result<T> + Send + Sync>;

/// Shape of the loader.
#[derive(Debug, Clone)]
pub struct LoaderSpec {
    pub len: u64,
    pub seed: u64,
    pub shuffle: bool,
    /// Per-rank batch size.
    pub batch: usize,
    pub rank: usize,
    pub world: usize,
    /// Batches computed ahead on the background thread (0 = synchronous).
    pub prefetch: usize,
}

type Produced<T> = (u64, Result<Vec<T>>);

/// One stream's loader.
pub struct Loader<T: Send + 'static> {
    spec: LoaderSpec,
    sample: SampleFn<T>,
    position: StreamPosition,
    worker: Option<(Receiver<Produced<T>>, JoinHandle<()>)>,
    /// Seconds blocked in [`Loader::next_batch`] since the last [`Loader::take_wait`].
    wait_s: f64,
}

impl<T: Send + 'static> Loader<T> {
    pub fn new(spec: LoaderSpec, sample: SampleFn<T>) -> Result<Self> {
        if spec.len == 0 {
            return Err(anyhow!("dataset is empty"));
        }
        Ok(Self { spec, sample, position: StreamPosition::default(), worker: None, wait_s: 0.0 })
    }

    pub fn position(&self) -> StreamPosition {
        self.position
    }

    /// Moves to `pos` (from a checkpoint); prefetched batches are discarded.
    pub fn restore(&mut self, pos: StreamPosition) {
        self.worker = None;
        self.position = pos;
    }

    /// Seconds spent waiting for data since the last call.
    pub fn take_wait(&mut self) -> f64 {
        std::mem::take(&mut self.wait_s)
    }

    fn step_len(&self) -> u64 {
        (self.spec.batch * self.spec.world) as u64
    }

    fn start_worker(&mut self) {
        let (tx, rx) = sync_channel(self.spec.prefetch);
        let (spec, sample, start, step) = (self.spec.clone(), Arc::clone(&self.sample), self.position.cursor, self.step_len());
        let handle = std::thread::spawn(move || {
            let mut sampler = EpochSampler::new(spec.len, spec.seed, spec.shuffle);
            let mut cursor = start;
            loop {
                let batch = rank_samples(&mut sampler, &spec, cursor, &*sample);
                if tx.send((cursor, batch)).is_err() {
                    return; // the loader was dropped or restored
                }
                cursor += step;
            }
        });
        self.worker = Some((rx, handle));
    }

    /// This rank's next batch; advances the global position by W·B.
    pub fn next_batch(&mut self) -> Result<Vec<T>> {
        let t0 = Instant::now();
        let batch = if self.spec.prefetch == 0 {
            let mut sampler = EpochSampler::new(self.spec.len, self.spec.seed, self.spec.shuffle);
            rank_samples(&mut sampler, &self.spec, self.position.cursor, &*self.sample)
        } else {
            if self.worker.is_none() {
                self.start_worker();
            }
            let (rx, _) = self.worker.as_ref().expect("started");
            let (cursor, batch) = rx.recv().map_err(|_| anyhow!("data loader thread stopped"))?;
            debug_assert_eq!(cursor, self.position.cursor);
            batch
        };
        self.wait_s += t0.elapsed().as_secs_f64();
        self.position.cursor += self.step_len();
        batch
    }
}

/// This rank's samples of the step starting at `cursor`.
fn rank_samples<T>(sampler: &mut EpochSampler, spec: &LoaderSpec, cursor: u64, sample: &(dyn Fn(u64, u64) -> Result<T> + Send + Sync)) -> Result<Vec<T>> {
    let first = cursor + (spec.rank * spec.batch) as u64;
    let idx = sampler.rank_batch(cursor, spec.rank, spec.batch);
    idx.into_iter().zip(first..).map(|(i, pos)| sample(i, pos)).collect()
}

impl<T: Send + 'static> Drop for Loader<T> {
    fn drop(&mut self) {
        // Dropping the receiver ends the worker at its next send.
        self.worker = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn loader(prefetch: usize, rank: usize, world: usize) -> Loader<u64> {
        let spec = LoaderSpec { len: 37, seed: 5, shuffle: true, batch: 3, rank, world, prefetch };
        Loader::new(spec, Arc::new(|i, _| Ok(i * 10))).unwrap()
    }

    #[test]
    fn restored_position_gives_the_same_next_batches() {
        let mut a = loader(2, 0, 1);
        for _ in 0..5 {
            a.next_batch().unwrap();
        }
        let saved = a.position();
        let expect: Vec<Vec<u64>> = (0..6).map(|_| a.next_batch().unwrap()).collect();
        let mut b = loader(2, 0, 1);
        b.next_batch().unwrap();
        b.restore(saved);
        let got: Vec<Vec<u64>> = (0..6).map(|_| b.next_batch().unwrap()).collect();
        assert_eq!(expect, got);
        // Prefetching does not change what is produced.
        let mut c = loader(0, 0, 1);
        c.restore(saved);
        assert_eq!(expect[0], c.next_batch().unwrap());
    }

    #[test]
    fn ranks_get_disjoint_slices() {
        let mut r0 = loader(1, 0, 2);
        let mut r1 = loader(1, 1, 2);
        for _ in 0..4 {
            let (a, b) = (r0.next_batch().unwrap(), r1.next_batch().unwrap());
            assert!(a.iter().all(|x| !b.contains(x)), "{a:?} {b:?}");
        }
    }

    #[test]
    fn sample_errors_surface() {
        let spec = LoaderSpec { len: 4, seed: 0, shuffle: false, batch: 2, rank: 0, world: 1, prefetch: 1 };
        let mut l: Loader<u64> = Loader::new(spec, Arc::new(|i, _| if i == 3 { Err(anyhow!("record {i} is corrupt")) } else { Ok(i) })).unwrap();
        assert!(l.next_batch().is_ok());
        assert!(l.next_batch().unwrap_err().to_string().contains("record 3"));
    }
}
