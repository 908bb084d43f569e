//! Adding pairs to a project: a rollout file made with `--group 2` (lines 2k and 2k+1 start
//! from the same state) becomes content-addressed trajectories (and, unless asked not to,
//! rendered videos) in the data dir, then one database transaction records the batch, its
//! pairs, their synthetic labels, gold pairs and repeats. The files are written first, so a
//! crash leaves at most unreferenced objects, never a row pointing at nothing. With a segment
//! spec each pair is shown as clips of one window of steps (`data::segment`): the window is
//! drawn per pair (a branch pair's starts at its branch), only its steps are rendered, and the synthetic label compares its rewards.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::data::objects::Objects;
use crate::data::prefs::Score;
use crate::data::segment::{SegmentSpec, branch_clip, shown_return};
use crate::data::trajectory::{Trajectory, TrajectoryReader, read_file};
use crate::render::job::{RenderChoice, render_all};
use crate::rollout::VisibleBranch;
use crate::store::catalog::{NewBatch, NewPair, NewTrajectory};

#[derive(Clone, Debug)]
pub struct AddPairs {
    pub trajectories: PathBuf,
    /// Human labels wanted per pair (redundancy k; 0: synthetic labels only, never shown).
    pub labels_per_pair: u32,
    /// Render videos now (pairs without videos are not handed to labelers).
    pub render: bool,
    pub render_choice: RenderChoice,
    pub threads: usize,
    /// Share of pairs with the largest return gaps marked gold.
    pub gold_fraction: f64,
    /// Share of pairs also added as a repeat (storage order swapped).
    pub repeat_fraction: f64,
    /// Seed of the repeat selection.
    pub seed: u64,
    /// What the stored synthetic labels compare (the return, or the return without the
    /// injected noise's own control cost).
    pub score: Score,
    /// Label clips of a window of steps, not whole episodes.
    pub segment: Option<SegmentSpec>,
    /// The project the batch joins (`store::projects`).
    pub project_id: i64,
    /// That project's env, where it has one: a file of another env is refused before any
    /// rendering.
    pub project_env: Option<String>,
    /// Which of the file's pairs join (all of them by default).
    pub filter: PairFilter,
}

/// Which of a file's pairs are added, in file order: those that pass `only_terminated`, up to
/// `max_pairs` of them. The others are not stored, rendered or shown.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PairFilter {
    /// Only the pairs in which a trajectory terminated before the time limit (a Humanoid
    /// that fell): with `rollout --branch-before-end`, the pairs at the base's failures, the
    /// ones whose label says which twin put the fall off (docs/results.md).
    pub only_terminated: bool,
    /// At most this many pairs (the first that pass), e.g. a labeling budget.
    pub max_pairs: Option<usize>,
}

impl PairFilter {
    /// The pairs (consecutive trajectories 2k, 2k+1) that pass, in order; an error names why
    /// none did.
    pub fn apply(self, trajs: Vec<Trajectory>) -> Result<Vec<Trajectory>, String> {
        if self.max_pairs == Some(0) {
            return Err("the most pairs to add must be at least 1, got 0".into());
        }
        let total = trajs.len() / 2;
        let mut kept = Vec::with_capacity(trajs.len());
        let mut it = trajs.into_iter();
        while let (Some(a), Some(b)) = (it.next(), it.next()) {
            if self.max_pairs.is_some_and(|m| kept.len() / 2 >= m) {
                break;
            }
            if self.only_terminated && !(a.terminated || b.terminated) {
                continue;
            }
            kept.push(a);
            kept.push(b);
        }
        if kept.is_empty() {
            return Err(format!(
                "none of its {total} pairs has a trajectory that terminated before the time \
                 limit (only such pairs were asked for: --only-terminated)"
            ));
        }
        Ok(kept)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error(transparent)]
    Trajectory(#[from] crate::data::trajectory::TrajectoryError),
    #[error(transparent)]
    Object(#[from] crate::data::objects::ObjectError),
    #[error(transparent)]
    Render(#[from] crate::render::RenderError),
    #[error("{path}: {problem}")]
    Input { path: PathBuf, problem: String },
}

/// The segment spec of `pairs add --branch-clip`: each branch pair of the file shown as its
/// noise window plus `tail` steps (`None`: the env's, [`VisibleBranch`]), read from the
/// file's first pair (a rollout's windows all have one length; the longer twin's, where one
/// fell inside it). A file without branch pairs is refused by name.
pub fn branch_clip_spec(path: &Path, tail: Option<usize>) -> Result<SegmentSpec, IngestError> {
    let input = |problem: String| IngestError::Input {
        path: path.to_path_buf(),
        problem,
    };
    let mut reader = TrajectoryReader::open(path)?;
    let mut first = || -> Result<Trajectory, IngestError> {
        reader
            .next()
            .ok_or_else(|| input("holds no trajectories".into()))?
            .map_err(IngestError::from)
    };
    let (a, b) = (first()?, first()?);
    let windows = a
        .noise_window
        .zip(b.noise_window)
        .filter(|(x, y)| x[0] == y[0]);
    let Some((wa, wb)) = windows else {
        return Err(input(
            "--branch-clip shows a branch pair's window and the steps after it; these are not \
             branch pairs (roll out with --branch W or --visible)"
                .into(),
        ));
    };
    let longer = if wa[1] >= wb[1] { wa } else { wb };
    let tail = tail.unwrap_or_else(|| VisibleBranch::for_env(a.env_id).tail);
    Ok(branch_clip(longer, tail))
}

/// The entry check of every trajectory ([`Trajectory::admit`]: values the code can use, a
/// known env), before anything is stored.
fn admit_all(trajs: &[Trajectory]) -> Result<(), String> {
    for (i, t) in trajs.iter().enumerate() {
        t.admit().map_err(|e| format!("trajectory {i}: {e}"))?;
    }
    Ok(())
}

/// Stores the files of `cfg.trajectories` and describes the batch to record.
pub fn prepare(
    objects: &Objects,
    cfg: &AddPairs,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<NewBatch, IngestError> {
    let path = &cfg.trajectories;
    let input = |problem: String| IngestError::Input {
        path: path.clone(),
        problem,
    };
    if cfg.labels_per_pair > 100 {
        return Err(input(format!(
            "labels per pair must be 0 (synthetic labels only) to 100, got {}",
            cfg.labels_per_pair
        )));
    }
    for (name, f) in [("gold", cfg.gold_fraction), ("repeat", cfg.repeat_fraction)] {
        if !(0.0..=1.0).contains(&f) {
            return Err(input(format!(
                "the {name} fraction must be in [0, 1], got {f}"
            )));
        }
    }
    if let Some(s) = &cfg.segment {
        s.check().map_err(input)?;
        if cfg.score == Score::Task {
            return Err(input(
                "a segment pair's synthetic label compares the rewards of the shown steps; \
                 --score task needs whole episodes"
                    .into(),
            ));
        }
    }
    let trajs = read_file(path)?;
    admit_all(&trajs).map_err(input)?;
    if trajs.len() < 2 || trajs.len() % 2 != 0 {
        return Err(input(format!(
            "holds {} trajectories; pairs need an even number of at least 2 (lines 2k, 2k+1)",
            trajs.len()
        )));
    }
    let first = &trajs[0];
    if let Some(env) = cfg
        .project_env
        .as_deref()
        .filter(|e| *e != first.env_id.as_str())
    {
        return Err(input(format!(
            "holds {} pairs; the project is for {env}",
            first.env_id
        )));
    }
    for (k, pair) in trajs.chunks(2).enumerate() {
        let (a, b) = (&pair[0], &pair[1]);
        if a.spec() != first.spec() || b.spec() != first.spec() {
            return Err(input(format!(
                "pair {k} (lines {}, {}) is not of {}; a batch holds one env",
                2 * k + 1,
                2 * k + 2,
                first.env_id
            )));
        }
        if a.qpos0 != b.qpos0 || a.qvel0 != b.qvel0 {
            return Err(input(format!(
                "lines {} and {} do not start from the same state; roll out with --group 2",
                2 * k + 1,
                2 * k + 2
            )));
        }
        if a.policy != b.policy {
            return Err(input(format!(
                "lines {} and {} come from different policies ({} and {})",
                2 * k + 1,
                2 * k + 2,
                a.policy,
                b.policy
            )));
        }
    }
    let in_file = trajs.len() / 2;
    let trajs = cfg.filter.apply(trajs).map_err(input)?;
    let first = &trajs[0];
    // Each pair's window (drawn on its own stream, so the repeat draws stay as without
    // segments), and each trajectory's.
    let windows: Option<Vec<[usize; 2]>> = cfg.segment.map(|s| {
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng.set_stream(1);
        trajs
            .chunks(2)
            .map(|p| {
                // A branch pair's clip starts at its branch (`SegmentSpec::window`).
                let drawn = |n| rng.random_range(0..n);
                // A branch pair's twins share the window's start; its end is cut short in a
                // twin that ended inside it.
                let branch = p[0]
                    .noise_window
                    .zip(p[1].noise_window)
                    .filter(|(a, b)| a[0] == b[0])
                    .map(|(a, _)| a[0]);
                s.window(p[0].len(), p[1].len(), branch, drawn)
            })
            .collect()
    });
    let traj_windows: Option<Vec<[usize; 2]>> = windows
        .as_ref()
        .map(|w| w.iter().flat_map(|&w| [w, w]).collect());
    let score = |i: usize| match &traj_windows {
        Some(w) => shown_return(&trajs[i], w[i]),
        None => cfg.score.of(&trajs[i]),
    };
    let videos = if cfg.render {
        let dir = tempfile::tempdir_in(objects.root().join("tmp"))
            .map_err(|e| input(format!("a temporary render folder in the data dir: {e}")))?;
        let rendered = render_all(
            &trajs,
            traj_windows.as_deref(),
            dir.path(),
            "t",
            cfg.render_choice,
            cfg.threads,
            progress,
        )?;
        let mut v = Vec::with_capacity(rendered.len());
        for r in rendered {
            v.push(Some((
                objects.put_file(&r.video, "mp4")?,
                objects.put_file(&r.poster, "png")?,
            )));
        }
        v
    } else {
        vec![None; trajs.len()]
    };
    let mut out = Vec::with_capacity(trajs.len());
    for (i, (t, video)) in trajs.iter().zip(videos).enumerate() {
        out.push(NewTrajectory {
            object: objects.put_trajectory(t)?,
            seed: t.seed,
            policy_seed: t.policy_seed,
            temperature: t.temperature,
            steps: t.len(),
            episode_return: t.episode_return(),
            label_score: score(i),
            terminated: t.terminated,
            truncated: t.truncated,
            video,
        });
    }
    let n_pairs = trajs.len() / 2;
    let gap = |a: Option<f64>, b: Option<f64>| match (a, b) {
        (Some(a), Some(b)) => (a - b).abs(),
        _ => 0.0,
    };
    // Gold by the gap the synthetic label sees in a segment pair, else the return gap.
    let gaps: Vec<f64> = (0..n_pairs)
        .map(|k| match &windows {
            Some(_) => gap(score(2 * k), score(2 * k + 1)),
            None => gap(
                trajs[2 * k].episode_return(),
                trajs[2 * k + 1].episode_return(),
            ),
        })
        .collect();
    // Gold pairs are those whose answer the rewards make plain: none without rewards.
    let gold_fraction = if trajs.iter().all(Trajectory::has_rewards) {
        cfg.gold_fraction
    } else {
        0.0
    };
    let gold = gold_pairs(&gaps, gold_fraction);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let pairs = (0..n_pairs)
        .map(|k| NewPair {
            a: 2 * k,
            b: 2 * k + 1,
            seed: trajs[2 * k].seed,
            gold: gold[k],
            repeat: rng.random::<f64>() < cfg.repeat_fraction,
            segment: windows.as_ref().map(|w| w[k]),
        })
        .collect();
    Ok(NewBatch {
        project_id: cfg.project_id,
        env_id: first.env_id.to_string(),
        policy: first.policy.clone(),
        policy_config: policy_config(&first.policy),
        temperature: first.temperature,
        source: path.display().to_string(),
        wanted: cfg.labels_per_pair,
        trajectories: out,
        pairs,
        not_added: in_file - n_pairs,
    })
}

/// Renders line `index` of the trajectory file `path` as a project's example clip (the
/// labeling camera and preset) and stores video and poster; returns their object ids. `env`:
/// the project's env, which the trajectory must be of.
pub fn prepare_example(
    objects: &Objects,
    path: &Path,
    index: usize,
    env: Option<&str>,
) -> Result<(String, String), IngestError> {
    let input = |problem: String| IngestError::Input {
        path: path.to_path_buf(),
        problem,
    };
    let mut trajs = read_file(path)?;
    admit_all(&trajs).map_err(input)?;
    let n = trajs.len();
    if index >= n {
        return Err(input(format!("holds {n} trajectories, no index {index}")));
    }
    let t = trajs.swap_remove(index);
    if let Some(env) = env.filter(|e| *e != t.env_id.as_str()) {
        return Err(input(format!(
            "trajectory {index} is of {}; the project is for {env}",
            t.env_id
        )));
    }
    let dir = tempfile::tempdir_in(objects.root().join("tmp"))
        .map_err(|e| input(format!("a temporary render folder in the data dir: {e}")))?;
    let r = render_all(
        std::slice::from_ref(&t),
        None,
        dir.path(),
        "example",
        RenderChoice::default(),
        1,
        &|_| {},
    )?;
    Ok((
        objects.put_file(&r[0].video, "mp4")?,
        objects.put_file(&r[0].poster, "png")?,
    ))
}

/// The `ceil(fraction * n)` pairs with the largest (non-zero) return gaps.
fn gold_pairs(gaps: &[f64], fraction: f64) -> Vec<bool> {
    let k = (fraction * gaps.len() as f64).ceil() as usize;
    let mut order: Vec<usize> = (0..gaps.len()).collect();
    order.sort_by(|&a, &b| gaps[b].total_cmp(&gaps[a]));
    let mut gold = vec![false; gaps.len()];
    for &i in order.iter().take(k) {
        gold[i] = gaps[i] > 0.0;
    }
    gold
}

/// A checkpoint policy's config.json, copied into the database with the batch.
fn policy_config(policy: &str) -> Option<String> {
    let p = Path::new(policy).join("config.json");
    std::fs::read_to_string(p).ok()
}

#[cfg(test)]
mod tests {
    use super::{PairFilter, gold_pairs};
    use crate::data::trajectory::Trajectory;
    use crate::sim::EnvId;

    /// Pair k's two trajectories (seed k), the first terminated where `fell[k]`.
    fn pairs(fell: &[bool]) -> Vec<Trajectory> {
        let t = |seed: u64, terminated: bool| Trajectory {
            env_id: EnvId::CartPoleV1,
            obs_layout: None,
            seed,
            policy: "zero".into(),
            policy_seed: None,
            temperature: None,
            qpos0: vec![0.0; 2],
            qvel0: vec![0.0; 2],
            observations: vec![vec![0.0; 4]; 2],
            actions: crate::data::trajectory::Actions::Discrete(vec![1]),
            rewards: vec![1.0],
            reward_terms: Default::default(),
            terminated,
            truncated: !terminated,
            noise_window: None,
            noise_cost: None,
            qpos: vec![vec![0.0; 2]; 2],
            qvel: vec![vec![0.0; 2]; 2],
        };
        (0..fell.len() as u64)
            .flat_map(|k| [t(k, fell[k as usize]), t(k, false)])
            .collect()
    }

    fn seeds(t: &[Trajectory]) -> Vec<u64> {
        t.iter().map(|t| t.seed).collect()
    }

    #[test]
    fn the_filter_keeps_whole_pairs_in_order_up_to_the_most_asked_for() {
        let all = pairs(&[false, true, false, true, true]);
        assert_eq!(
            seeds(&PairFilter::default().apply(all.clone()).unwrap()),
            vec![0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
        );
        let only = PairFilter {
            only_terminated: true,
            max_pairs: None,
        };
        assert_eq!(
            seeds(&only.apply(all.clone()).unwrap()),
            vec![1, 1, 3, 3, 4, 4]
        );
        let two = PairFilter {
            only_terminated: true,
            max_pairs: Some(2),
        };
        assert_eq!(seeds(&two.apply(all.clone()).unwrap()), vec![1, 1, 3, 3]);
        let first = PairFilter {
            only_terminated: false,
            max_pairs: Some(1),
        };
        assert_eq!(seeds(&first.apply(all).unwrap()), vec![0, 0]);
    }

    #[test]
    fn a_filter_that_keeps_nothing_says_why() {
        let only = PairFilter {
            only_terminated: true,
            max_pairs: None,
        };
        let e = only.apply(pairs(&[false, false])).unwrap_err();
        assert!(
            e.contains("none of its 2 pairs") && e.contains("--only-terminated"),
            "{e}"
        );
        let zero = PairFilter {
            only_terminated: false,
            max_pairs: Some(0),
        };
        assert!(
            zero.apply(pairs(&[true]))
                .unwrap_err()
                .contains("at least 1")
        );
    }

    #[test]
    fn gold_takes_the_largest_gaps() {
        assert_eq!(
            gold_pairs(&[1.0, 5.0, 0.0, 3.0], 0.5),
            vec![false, true, false, true]
        );
        assert_eq!(gold_pairs(&[0.0, 0.0], 1.0), vec![false, false]);
        assert_eq!(gold_pairs(&[1.0, 2.0], 0.0), vec![false, false]);
    }
}
