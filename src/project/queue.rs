//! The labeling queue ordered by what the current policy would learn most from (issue #28):
//! every pair of a project that still wants labels gets a priority by a strategy, and the
//! lease hands out the highest first (store::labels::lease). Scoring again (a new policy)
//! replaces the order; pairs added after a scoring wait behind the scored ones (priority 0)
//! until the next.
//!
//! - `uncertainty`: the policy's smallest |log pi(a) - log pi(b)| first (learn::select), the
//!   pairs it is least sure about; needs the policy, reads each pair's two trajectories one
//!   pair at a time (memory stays one pair's, whatever the queue's length).
//! - `gap`: the largest return gap first (whole episodes, as the paper's); pairs without
//!   rewards (a registered model's) last.
//! - `random`: an order drawn from the seed.
//!
//! A strategy only orders; the priority written is the pair's rank (n for the first, 1 for
//! the last), so scorings of different strategies compare by position.

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand::seq::SliceRandom;

use crate::data::objects::{ObjectError, Objects};
use crate::data::prefs::LoadedPair;
use crate::learn::dpo::DpoError;
use crate::learn::select::{self, Strategy};
use crate::policy::{Policy, PolicyError};
use crate::store::queue::{self as db, Scoring, Waiting};
use crate::store::{Store, StoreError};

#[derive(Debug, thiserror::Error)]
pub enum QueueError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Objects(#[from] ObjectError),
    #[error("the policy {}: {source}", path.display())]
    Policy { path: PathBuf, source: PolicyError },
    #[error("the uncertainty strategy needs a policy (--policy CKPT)")]
    NoPolicy,
    #[error("the policy {} is for {policy_env}; pair {pair} is of {pair_env}", path.display())]
    WrongEnv {
        path: PathBuf,
        policy_env: String,
        pair: i64,
        pair_env: String,
    },
    #[error("scoring pair {pair}: {source}")]
    Score { pair: i64, source: DpoError },
    #[error("the scoring thread: {0}")]
    Join(String),
}

/// Scores every pair of `project` that still wants labels and writes the order. `policy`:
/// the checkpoint the uncertainty strategy asks (the project's current policy).
pub async fn score(
    store: &Store,
    objects: &Objects,
    project: i64,
    strategy: Strategy,
    policy: Option<&Path>,
    seed: u64,
) -> Result<Scoring, QueueError> {
    let waiting = db::waiting(&store.read, project).await?;
    let objects = objects.clone();
    let policy_path = policy.map(Path::to_path_buf);
    let (order, policy_name) = tokio::task::spawn_blocking(move || {
        order(&objects, &waiting, strategy, policy_path.as_deref(), seed).map(|o| {
            let ids: Vec<i64> = o.iter().map(|&i| waiting[i].id).collect();
            (ids, policy_path)
        })
    })
    .await
    .map_err(|e| QueueError::Join(e.to_string()))??;
    let n = order.len();
    let priorities: Vec<(i64, f64)> = order
        .iter()
        .enumerate()
        .map(|(rank, &id)| (id, (n - rank) as f64))
        .collect();
    let policy_name = match (strategy, policy_name) {
        (Strategy::Uncertainty, Some(p)) => p.display().to_string(),
        _ => String::new(),
    };
    Ok(db::set_priorities(
        &store.write,
        project,
        &policy_name,
        &strategy.to_string(),
        &priorities,
    )
    .await?)
}

/// The indices of `waiting` in the order `strategy` takes them (stable: ties keep id order).
fn order(
    objects: &Objects,
    waiting: &[Waiting],
    strategy: Strategy,
    policy: Option<&Path>,
    seed: u64,
) -> Result<Vec<usize>, QueueError> {
    let mut idx: Vec<usize> = (0..waiting.len()).collect();
    match strategy {
        Strategy::Random => idx.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed)),
        Strategy::Gap => {
            let gap = |w: &Waiting| match (w.return_a, w.return_b) {
                (Some(a), Some(b)) => (a - b).abs(),
                _ => f64::NEG_INFINITY,
            };
            idx.sort_by(|&i, &j| gap(&waiting[j]).total_cmp(&gap(&waiting[i])));
        }
        Strategy::Uncertainty => {
            let path = policy.ok_or(QueueError::NoPolicy)?;
            let p = Policy::load(path).map_err(|source| QueueError::Policy {
                path: path.to_path_buf(),
                source,
            })?;
            let env = crate::policy::read_config(path)
                .map_err(|source| QueueError::Policy {
                    path: path.to_path_buf(),
                    source,
                })?
                .env_id;
            let mut u = Vec::with_capacity(waiting.len());
            for w in waiting {
                let a = objects.read_trajectory(&w.object_a)?;
                let b = objects.read_trajectory(&w.object_b)?;
                if a.env_id != env {
                    return Err(QueueError::WrongEnv {
                        path: path.to_path_buf(),
                        policy_env: env.to_string(),
                        pair: w.id,
                        pair_env: a.env_id.to_string(),
                    });
                }
                let pair = LoadedPair {
                    pair_id: w.id.to_string(),
                    tie: false,
                    chosen: a,
                    rejected: b,
                    segment: None,
                };
                u.push(
                    select::uncertainty(&p, &pair)
                        .map_err(|source| QueueError::Score { pair: w.id, source })?,
                );
            }
            idx.sort_by(|&i, &j| u[i].total_cmp(&u[j]));
        }
    }
    Ok(idx)
}
