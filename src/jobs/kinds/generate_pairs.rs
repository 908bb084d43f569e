//! `generate_pairs`: pairs rolled out from one start state each and stored as a batch of the
//! project (rendered now, or later by `render_pairs`), as `pairs add` stores them.

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::data::prefs::Score;
use crate::jobs::check::{checkpoint_dir, exists};
use crate::jobs::ctx::contact_sheet;
use crate::jobs::limits::{self, Estimate, MAX_PAIRS, range};
use crate::jobs::{Ctx, Job, JobEnd, JobError};
use crate::project::ingest::{AddPairs, PairFilter, prepare};
use crate::render::job::RenderChoice;
use crate::rollout::{PolicyChoice, RolloutConfig, VisibleBranch, rollout_to_file};
use crate::sim::{EnvId, EnvSpec};
use crate::store::catalog;

/// Pairs from one start state each, from a policy at a temperature (the paper: 1.25 Pusher).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct GeneratePairs {
    /// random, zero, or a checkpoint path on the server.
    pub policy: PolicyChoice,
    pub env: EnvId,
    pub pairs: usize,
    pub temperature: f32,
    pub seed: u64,
    /// Render the videos now; otherwise the server renders ahead of the labelers (a
    /// `render_pairs` job whenever fewer than a few pairs are ready).
    pub render: bool,
    /// Human labels wanted per pair; 0: synthetic labels only (never rendered or shown);
    /// absent: the project's (`project add --labels-per-pair`, 1 unless set).
    pub labels_per_pair: Option<u32>,
    /// Share of pairs whose synthetic label is the gold answer labelers are checked against.
    pub gold_fraction: f64,
    /// Share of pairs shown twice to the same labeler (self-agreement).
    pub repeat_fraction: f64,
    /// Branch pairs: the noise only in a window of this many steps, the mean elsewhere
    /// (`rollout --branch`). Absent: the paper's whole-episode sampling.
    pub branch: Option<usize>,
    /// Branch pairs at the base's failures (`rollout --branch-before-end`): where the
    /// deterministic episode from a pair's start ends early, the window is drawn among its
    /// last this-many steps. Needs `branch`.
    pub branch_before_end: Option<usize>,
    /// Add only the pairs in which a trajectory terminated before the time limit (`pairs add
    /// --only-terminated`); `pairs` is how many are rolled out.
    pub only_terminated: bool,
    /// What the synthetic labels compare: `return` (the paper's) or `task` (the return without
    /// the noise's own control cost, `label synthetic --score task`).
    pub score: Score,
    /// Segment labeling: each pair shown as clips of this many steps (`pairs add --segment`);
    /// absent: whole episodes.
    pub segment: Option<usize>,
    /// The segment's first step; absent: drawn per pair (`pairs add --segment-start`).
    pub segment_start: Option<usize>,
    /// The project the pairs join (`pairs add --project`); absent: `default`.
    pub project: Option<String>,
    /// Pairs a person can judge (`rollout --visible` then `pairs add --branch-clip`): the env's
    /// visible branch window (Pusher 10 steps of noise, Humanoid 20 before the base falls),
    /// each pair shown as that window and the steps after it. Sets branch, branch_before_end
    /// and segment, so it is refused with any of them.
    pub visible: bool,
}

impl GeneratePairs {
    /// The segment spec these parameters ask for (`visible`'s clip: from the branch, the
    /// window and its tail).
    pub fn segment_spec(&self) -> Option<crate::data::segment::SegmentSpec> {
        if self.visible {
            return Some(crate::data::segment::SegmentSpec {
                steps: VisibleBranch::for_env(self.env).clip_steps(),
                start: None,
            });
        }
        self.segment.map(|steps| crate::data::segment::SegmentSpec {
            steps,
            start: self.segment_start,
        })
    }

    /// The branch window and its placement (`visible`'s: the env's).
    fn branch_window(&self) -> (Option<usize>, Option<usize>) {
        if self.visible {
            let v = VisibleBranch::for_env(self.env);
            (Some(v.window), v.before_end)
        } else {
            (self.branch, self.branch_before_end)
        }
    }
}

impl Default for GeneratePairs {
    fn default() -> Self {
        GeneratePairs {
            policy: PolicyChoice::Random,
            env: EnvId::PusherV5,
            pairs: 20,
            temperature: 1.25,
            seed: 0,
            render: true,
            labels_per_pair: None,
            gold_fraction: 0.1,
            repeat_fraction: 0.05,
            branch: None,
            branch_before_end: None,
            only_terminated: false,
            score: Score::Return,
            segment: None,
            segment_start: None,
            project: None,
            visible: false,
        }
    }
}

impl Job for GeneratePairs {
    const KIND: &'static str = "generate_pairs";

    fn check(&self, m: &limits::Machine) -> Result<(), JobError> {
        if let PolicyChoice::Checkpoint(p) = &self.policy {
            checkpoint_dir("policy checkpoint", p)?;
        }
        range("pairs", self.pairs, 1, MAX_PAIRS)?;
        if let Some(k) = self.labels_per_pair {
            range("labels_per_pair", k as usize, 0, 100)?;
        }
        Estimate::pairs(self.env, self.pairs, self.render).fits(
            &format!("generate_pairs of {} {} pairs", self.pairs, self.env),
            m,
        )?;
        let sampling = matches!(self.policy, PolicyChoice::Checkpoint(_));
        if self.visible {
            if !sampling {
                return Err(JobError::refused(
                    "visible: a branch window needs a checkpoint policy",
                ));
            }
            for (set, name) in [
                (self.branch.is_some(), "branch"),
                (self.branch_before_end.is_some(), "branch_before_end"),
                (self.segment.is_some(), "segment"),
                (self.segment_start.is_some(), "segment_start"),
            ] {
                if set {
                    return Err(JobError::refused(format!(
                        "visible sets {name} (the env's visible window and clip): give one or the other"
                    )));
                }
            }
            if self.score == Score::Task {
                return Err(JobError::refused(
                    "visible: its clips' synthetic labels compare the shown steps' rewards; score task needs whole episodes",
                ));
            }
        }
        if let Some(w) = self.branch {
            let max = EnvSpec::new(self.env).build()?.max_episode_steps();
            if w == 0 || w > max || !sampling {
                return Err(JobError::refused(format!(
                    "branch {w}: a branch window needs a checkpoint policy and 1 to {max} steps ({})",
                    self.env
                )));
            }
        }
        if self.branch_before_end.is_some() && self.branch.is_none() {
            return Err(JobError::refused(
                "branch_before_end places a branch pair's window: it needs branch (the window's steps)",
            ));
        }
        if !(self.temperature > 0.0 && self.temperature.is_finite()) {
            return Err(JobError::refused(format!(
                "temperature must be > 0, got {}",
                self.temperature
            )));
        }
        if self.segment.is_none() && self.segment_start.is_some() {
            return Err(JobError::refused(
                "segment_start needs segment (the clip's steps)",
            ));
        }
        if let Some(s) = self.segment {
            let max = EnvSpec::new(self.env).build()?.max_episode_steps();
            if s == 0 || s > max {
                return Err(JobError::refused(format!(
                    "segment {s}: a segment is 1 to {max} steps ({})",
                    self.env
                )));
            }
            if self.score == Score::Task {
                return Err(JobError::refused(
                    "segment: a segment pair's synthetic label compares the shown steps' rewards; score task needs whole episodes",
                ));
            }
        }
        if let PolicyChoice::Checkpoint(p) = &self.policy {
            exists("policy checkpoint", &p.display().to_string())?;
        }
        Ok(())
    }

    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
        let env = self.env;
        let project = ctx.db(crate::store::projects::named(
            &ctx.store.read,
            self.project
                .as_deref()
                .unwrap_or(crate::store::projects::DEFAULT),
        ))?;
        if let Some(e) = project.env_id.as_deref().filter(|e| *e != env.as_str()) {
            return Err(JobEnd::Failed(format!(
                "project {:?} is for {e}, not {env}",
                project.name
            )));
        }
        let episodes = 2 * self.pairs;
        let file = ctx.dir.join("pairs.parquet");
        let config = RolloutConfig {
            spec: EnvSpec::new(env),
            policy: self.policy.clone(),
            episodes,
            seed: self.seed,
            threads: None,
            temperature: self.temperature,
            deterministic: false,
            group: 2,
            branch: self.branch_window().0,
            branch_before_end: self.branch_window().1,
        };
        ctx.log(format!(
            "rolling out {} pairs of {env} from {}",
            self.pairs, self.policy
        ));
        let s = rollout_to_file(&config, &file, |n| {
            let _ = ctx.progress(0.3 * n as f64 / episodes as f64, "rollout");
        })?;
        ctx.log(format!(
            "{} episodes, mean return {:.3}",
            s.episodes, s.mean_return
        ));
        if ctx.progress(0.3, "render").is_break() {
            return Err(JobEnd::Cancelled);
        }
        let add = AddPairs {
            trajectories: file.clone(),
            labels_per_pair: self
                .labels_per_pair
                .unwrap_or(project.labels_per_pair as u32),
            render: self.render,
            render_choice: RenderChoice::default(),
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            gold_fraction: self.gold_fraction,
            repeat_fraction: self.repeat_fraction,
            seed: self.seed,
            score: self.score,
            segment: self.segment_spec(),
            project_id: project.id,
            project_env: project.env_id.clone(),
            filter: PairFilter {
                only_terminated: self.only_terminated,
                max_pairs: None,
            },
        };
        let batch = prepare(&ctx.objects, &add, &|n| {
            let _ = ctx.progress(0.3 + 0.65 * n as f64 / episodes as f64, "render");
        })?;
        if ctx.cancelled() {
            return Err(JobEnd::Cancelled);
        }
        let added = ctx.db(catalog::add_batch(&ctx.store.write, &batch))?;
        ctx.artifact(
            "trajectories",
            &file,
            Some(env.as_str()),
            &format!("{} pairs from {}", self.pairs, self.policy),
        )?;
        if self.render {
            let posters: Vec<(String, String)> = batch
                .pairs
                .iter()
                .filter_map(|p| {
                    let poster =
                        |i: usize| batch.trajectories[i].video.as_ref().map(|v| v.1.clone());
                    Some((poster(p.a)?, poster(p.b)?))
                })
                .collect();
            contact_sheet(
                ctx,
                &posters,
                &format!("batch {}", added.batch),
                Some(env.as_str()),
            )?;
        }
        ctx.summary("batch", json!(added.batch));
        ctx.summary("pairs", json!(added.pairs.len()));
        ctx.summary("repeats", json!(added.repeats.len()));
        if self.only_terminated {
            ctx.summary("not_added", json!(batch.not_added));
        }
        ctx.summary("mean_return", json!(s.mean_return));
        ctx.log(format!(
            "batch {}: {} pairs ({} repeats{}){}",
            added.batch,
            added.pairs.len(),
            added.repeats.len(),
            if self.only_terminated {
                format!(
                    "; {} of {} rolled out not added: no trajectory terminated",
                    batch.not_added, self.pairs
                )
            } else {
                String::new()
            },
            if self.render {
                ", rendered"
            } else {
                ", not rendered (synthetic labels only)"
            }
        ));
        Ok(())
    }
}
