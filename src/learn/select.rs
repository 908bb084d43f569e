//! Which preference pairs to learn from next: the paper's active-learning strategies, and the
//! on-policy candidate pairs an iterative loop labels each round.

use rand::SeedableRng;
use rand::seq::SliceRandom;

use super::dpo::{DpoError, trajectory_log_prob};
use crate::data::prefs::{LoadedPair, Score};
use crate::data::trajectory::Trajectory;
use crate::policy::Policy;
use crate::rollout::{DEFAULT_BRANCH_WINDOW, PolicyChoice, RolloutConfig, rollout_with};
use crate::sim::{EnvId, SimError};

/// How the next pairs are chosen from a pool.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    /// The pool's own (shuffled) order.
    Random,
    /// Largest return gap first (the paper's).
    Gap,
    /// The policy's smallest |log pi(chosen) − log pi(rejected)| first: the pairs it is least
    /// sure about (the design the paper names as better).
    Uncertainty,
}

crate::serde_names!(Strategy, "strategy");

/// The indices `0..n` in a random order fixed by `seed` (the pool order every strategy of one
/// run shares).
pub fn shuffled(n: usize, seed: u64) -> Vec<usize> {
    let mut v: Vec<usize> = (0..n).collect();
    v.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    v
}

/// A pair's uncertainty under `policy`: |log pi(chosen) − log pi(rejected)| over the whole
/// trajectories (small: the policy finds both about equally likely).
pub fn uncertainty(policy: &Policy, p: &LoadedPair) -> Result<f64, DpoError> {
    Ok((trajectory_log_prob(policy, &p.chosen)? - trajectory_log_prob(policy, &p.rejected)?).abs())
}

/// `pool` (indices into `pairs`) in the order `strategy` takes them: `Random` keeps the pool's
/// order, `Gap` sorts by return gap (largest first), `Uncertainty` by [`uncertainty`] under
/// `policy` (smallest first). Sorts are stable, so ties keep the pool's order.
pub fn rank(
    strategy: Strategy,
    pool: &[usize],
    pairs: &[LoadedPair],
    policy: &Policy,
) -> Result<Vec<usize>, DpoError> {
    let mut order = pool.to_vec();
    match strategy {
        Strategy::Random => {}
        Strategy::Gap => {
            // Without rewards (a registered model's pairs) there is no gap: the order stays.
            let gap =
                |p: &LoadedPair| match (p.chosen.episode_return(), p.rejected.episode_return()) {
                    (Some(a), Some(b)) => (a - b).abs(),
                    _ => 0.0,
                };
            order.sort_by(|&i, &j| gap(&pairs[j]).total_cmp(&gap(&pairs[i])));
        }
        Strategy::Uncertainty => {
            let mut u = vec![0.0; pairs.len()];
            for &i in pool {
                u[i] = uncertainty(policy, &pairs[i])?;
            }
            order.sort_by(|&i, &j| u[i].total_cmp(&u[j]));
        }
    }
    Ok(order)
}

/// The noise scale the paper samples its pairs at: 0.33 on Humanoid, 1.25 elsewhere.
pub fn paper_temperature(env: EnvId) -> f32 {
    match env {
        EnvId::HumanoidV5 => 0.33,
        _ => 1.25,
    }
}

/// What an on-policy round rolls out.
#[derive(Clone, Debug)]
pub struct CandidateConfig {
    pub pairs: usize,
    pub seed: u64,
    pub temperature: f32,
    /// A branch window (see [`RolloutConfig::branch`]); `None`: whole-episode sampling.
    pub branch: Option<usize>,
    pub score: Score,
}

impl CandidateConfig {
    /// `rollout --group 2`'s defaults for `env`.
    pub fn defaults(env: EnvId, pairs: usize, seed: u64) -> Self {
        CandidateConfig {
            pairs,
            seed,
            temperature: paper_temperature(env),
            branch: Some(DEFAULT_BRANCH_WINDOW),
            score: Score::Return,
        }
    }
}

/// Fresh pairs from `policy` (named `name` in the trajectories), labelled synthetically by
/// `c.score` (higher wins, equal is a tie), as `rollout --group 2` and `label synthetic` make them.
pub fn candidate_pairs(
    policy: &Policy,
    name: &std::path::Path,
    c: &CandidateConfig,
    threads: Option<usize>,
) -> Result<Vec<LoadedPair>, crate::rollout::RolloutError> {
    let config = RolloutConfig {
        spec: policy.spec(),
        policy: PolicyChoice::Checkpoint(name.to_path_buf()),
        episodes: 2 * c.pairs,
        seed: c.seed,
        threads,
        temperature: c.temperature,
        deterministic: false,
        group: 2,
        branch: c.branch,
        branch_before_end: None,
    };
    let mut trajs: Vec<Trajectory> = Vec::with_capacity(2 * c.pairs);
    rollout_with(&config, Some(policy.into()), |t| {
        trajs.push(t.clone());
        Ok(())
    })?;
    let mut out = Vec::with_capacity(c.pairs);
    let mut it = trajs.into_iter();
    let mut k = 0;
    while let (Some(a), Some(b)) = (it.next(), it.next()) {
        let (Some(sa), Some(sb)) = (c.score.of(&a), c.score.of(&b)) else {
            return Err(SimError::NoNativeEnv {
                model: a.env_id.to_string(),
                what: "simulated labels".into(),
            }
            .into());
        };
        let (chosen, rejected) = if sb > sa { (b, a) } else { (a, b) };
        out.push(LoadedPair {
            pair_id: format!("onpolicy-{}-{k}", c.seed),
            tie: sa == sb,
            chosen,
            rejected,
            segment: None,
        });
        k += 1;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::trajectory::Actions;

    fn traj(reward: f64, action: f32) -> Trajectory {
        Trajectory {
            env_id: EnvId::PusherV5,
            obs_layout: None,
            seed: 0,
            policy: "test".into(),
            policy_seed: None,
            temperature: None,
            qpos0: vec![0.0; 11],
            qvel0: vec![0.0; 11],
            observations: (0..3).map(|i| vec![0.1 * i as f64; 23]).collect(),
            actions: Actions::Box(vec![vec![action; 7]; 2]),
            rewards: vec![reward, 0.0],
            reward_terms: Default::default(),
            terminated: false,
            truncated: false,
            noise_window: None,
            noise_cost: None,
            qpos: vec![vec![0.0; 11]; 3],
            qvel: vec![vec![0.0; 11]; 3],
        }
    }

    fn pair(id: &str, chosen_r: f64, rejected_r: f64) -> LoadedPair {
        LoadedPair {
            pair_id: id.into(),
            tie: false,
            chosen: traj(chosen_r, 0.0),
            rejected: traj(rejected_r, 0.5),
            segment: None,
        }
    }

    fn net() -> Policy {
        Policy::Mlp(
            crate::policy::GaussianMlp::new(
                crate::sim::EnvSpec::new(EnvId::PusherV5),
                &[8],
                -0.3,
                2,
            )
            .unwrap(),
        )
    }

    #[test]
    fn strategies_parse_and_print() {
        for s in [Strategy::Random, Strategy::Gap, Strategy::Uncertainty] {
            assert_eq!(s.to_string().parse::<Strategy>().unwrap(), s);
            assert_eq!(
                serde_json::to_value(s).unwrap(),
                serde_json::json!(s.to_string())
            );
        }
        let e = "largest".parse::<Strategy>().unwrap_err();
        assert!(e.contains("largest") && e.contains("uncertainty"), "{e}");
    }

    #[test]
    fn shuffles_are_fixed_by_the_seed() {
        let a = shuffled(50, 7);
        assert_eq!(a, shuffled(50, 7));
        assert_ne!(a, shuffled(50, 8));
        let mut s = a.clone();
        s.sort();
        assert_eq!(s, (0..50).collect::<Vec<_>>());
    }

    #[test]
    fn gap_and_random_orders() {
        let pairs = vec![
            pair("a", 1.0, 0.0),
            pair("b", 5.0, 0.0),
            pair("c", 3.0, 0.0),
        ];
        let policy = net();
        let pool = [2, 0, 1];
        assert_eq!(
            rank(Strategy::Random, &pool, &pairs, &policy).unwrap(),
            [2, 0, 1]
        );
        assert_eq!(
            rank(Strategy::Gap, &pool, &pairs, &policy).unwrap(),
            [1, 2, 0]
        );
        // Only the pool is ranked.
        assert_eq!(
            rank(Strategy::Gap, &[0, 2], &pairs, &policy).unwrap(),
            [2, 0]
        );
    }

    #[test]
    fn uncertainty_ranks_the_closest_pair_first() {
        // Pair "same" has identical trajectories: its margin is exactly 0, so it comes first
        // whatever the network; the others have margins > 0.
        let mut same = pair("same", 1.0, 0.0);
        same.rejected = same.chosen.clone();
        let pairs = vec![pair("x", 1.0, 0.0), same, pair("y", 2.0, 0.0)];
        let policy = net();
        assert_eq!(uncertainty(&policy, &pairs[1]).unwrap(), 0.0);
        assert!(uncertainty(&policy, &pairs[0]).unwrap() > 0.0);
        let order = rank(Strategy::Uncertainty, &[0, 1, 2], &pairs, &policy).unwrap();
        assert_eq!(order[0], 1);
    }
}
