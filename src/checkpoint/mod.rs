//! Checkpoints: a directory per step of safetensors files plus a manifest, committed atomically,
//! verified by checksum on load, pruned to the newest k, and found again by the resume rule.

mod background;
mod changes;
mod manifest;
mod resume;
mod store;

pub use background::{AsyncSaver, SaveTiming};
pub use changes::{check_resume_changes, GLOBAL_BATCH};
pub use manifest::{FileEntry, Manifest, RankRecord, TensorEntry, MANIFEST};
pub use resume::{find_resume_point, ResumePoint};
pub use store::{failpoint, load_tensor, resolve_checkpoint_dir, step_dir_name, verify, write_rank_files, CheckpointStore, Commit, FilePayload, SaveRequest};
