//! Evaluations that are computed once: a greedy evaluation of a checkpoint is deterministic (the
//! same weights, seeds and binary give the same returns, bit for bit), so the jobs that pair a
//! fine-tuned policy with its base on the same seeds (`train_dpo`, `active_learning`,
//! `evaluate`) reuse the base's returns instead of running its episodes again: on Humanoid a
//! 500-episode base evaluation is minutes of both cores, paid by every job of a loop.
//!
//! Entries live in `<data>/cache/evaluations/<key>.json`, the key a sha256 over the
//! checkpoint's files (`config.json`, `model.safetensors`), the evaluation's settings (episodes,
//! seed, temperature) and this binary's own bytes (another build may simulate differently). A
//! stochastic evaluation is never cached. An entry is written whole (a temporary file renamed)
//! and one that does not parse is recomputed and replaced.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use sha2::{Digest, Sha256};

use crate::learn::eval::{EvalConfig, EvalSummary, evaluate};
use crate::rollout::RolloutError;

/// sha256 of this process's executable (empty if it cannot be read: nothing is cached then).
fn binary_hash() -> &'static [u8] {
    static HASH: OnceLock<Vec<u8>> = OnceLock::new();
    HASH.get_or_init(|| {
        let hash = || -> std::io::Result<Vec<u8>> {
            use std::io::Read;
            let mut f = std::fs::File::open(std::env::current_exe()?)?;
            let mut h = Sha256::new();
            let mut buf = vec![0u8; 1 << 20];
            loop {
                let n = f.read(&mut buf)?;
                if n == 0 {
                    break;
                }
                h.update(&buf[..n]);
            }
            Ok(h.finalize().to_vec())
        };
        hash().unwrap_or_default()
    })
}

/// The cache key of evaluating `checkpoint` with `c`; `None` where it is not cacheable.
fn key(checkpoint: &Path, c: &EvalConfig) -> Option<String> {
    if !c.deterministic || binary_hash().is_empty() {
        return None;
    }
    let mut h = Sha256::new();
    h.update(b"pairlab evaluation v1\0");
    h.update(binary_hash());
    for f in ["config.json", "model.safetensors"] {
        let bytes = std::fs::read(checkpoint.join(f)).ok()?;
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
    }
    h.update((c.episodes as u64).to_le_bytes());
    h.update(c.seed.to_le_bytes());
    h.update(c.temperature.to_le_bytes());
    Some(hex::encode(h.finalize()))
}

fn entry(data: &Path, key: &str) -> PathBuf {
    data.join("cache")
        .join("evaluations")
        .join(format!("{key}.json"))
}

/// [`evaluate`], or the same evaluation made before by this binary on these weights and seeds
/// (read back from `data`'s cache). The second value says whether it was reused. The summary
/// names `checkpoint` as given now.
pub fn evaluate_cached(
    data: &Path,
    checkpoint: &Path,
    c: &EvalConfig,
) -> Result<(EvalSummary, bool), RolloutError> {
    let Some(k) = key(checkpoint, c) else {
        return Ok((evaluate(checkpoint, c)?, false));
    };
    let path = entry(data, &k);
    if let Ok(bytes) = std::fs::read(&path)
        && let Ok(mut s) = serde_json::from_slice::<EvalSummary>(&bytes)
        && s.returns.len() == c.episodes
    {
        s.checkpoint = checkpoint.display().to_string();
        return Ok((s, true));
    }
    let s = evaluate(checkpoint, c)?;
    // A cache that cannot be written costs only the next evaluation.
    let write = || -> std::io::Result<()> {
        let dir = path.parent().expect("an entry has a directory");
        std::fs::create_dir_all(dir)?;
        let mut tmp = tempfile::NamedTempFile::new_in(dir)?;
        std::io::Write::write_all(&mut tmp, &serde_json::to_vec(&s).expect("serializes"))?;
        tmp.as_file().sync_data()?;
        tmp.persist(&path).map_err(|e| e.error)?;
        Ok(())
    };
    if let Err(e) = write() {
        tracing::warn!("evaluation cache {}: {e}", path.display());
    }
    Ok((s, false))
}
