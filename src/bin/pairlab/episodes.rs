//! Commands on episodes and trajectory files: `rollout`, `render`, `label synthetic`,
//! `import minari`, `envs`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand};

use pairlab::data::minari::import_to_file;
use pairlab::data::prefs::{Score, label_synthetic};
use pairlab::data::trajectory::read_file;
use pairlab::render::job::{RenderChoice, render_all};
use pairlab::render::{Camera, Preset};
use pairlab::rollout::{
    DEFAULT_BRANCH_WINDOW, PolicyChoice, RolloutConfig, VisibleBranch, rollout_to_file,
};
use pairlab::sim::{ActionSpace, EnvId, EnvSpec, HumanoidObs};

use crate::{progress_bar, say};

#[derive(Args)]
pub struct Rollout {
    /// Pusher-v5, Humanoid-v5 or CartPole-v1, or a model (`pairlab models list`): Gymnasium's
    /// or one registered in --data; a model's trajectories have no rewards.
    #[arg(long)]
    env: EnvId,
    /// A data dir whose registered models --env may name.
    #[arg(long, env = "PAIRLAB_DATA")]
    data: Option<PathBuf>,
    /// random, zero, or a policy checkpoint.
    #[arg(long, default_value = "random")]
    policy: PolicyChoice,
    #[arg(long, default_value_t = 1)]
    episodes: usize,
    /// Episode i resets with seed + i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
    /// Worker threads (default: all cores). The output does not depend on it.
    #[arg(long)]
    threads: Option<usize>,
    /// Humanoid's observation layout: v5-348 (default) or v4-376.
    #[arg(long, value_parser = parse_layout)]
    obs_layout: Option<HumanoidObs>,
    /// A checkpoint policy's action-noise scale (the paper: 1.25 Pusher, 0.33 Humanoid).
    #[arg(long, default_value_t = 1.0)]
    temperature: f32,
    /// A checkpoint policy acts with its mean.
    #[arg(long)]
    deterministic: bool,
    /// Consecutive episodes sharing a start state (2 = preference pairs).
    #[arg(long, default_value_t = 1)]
    group: usize,
    /// Branch pairs: sample only in a window of this many steps (its start drawn per group,
    /// shared by the group), act with the mean elsewhere. Default with --group 2 or more and
    /// a sampling checkpoint policy: 1 (the pairs DPO learns most from, docs/results.md).
    #[arg(long)]
    branch: Option<usize>,
    /// Sample every step of every episode (the paper's pairs) instead of branch pairs.
    #[arg(long, conflicts_with = "branch")]
    whole_episode: bool,
    /// Branch pairs at the base's failures: where the deterministic episode from a pair's start
    /// ends early (a fall), its window is drawn among that episode's last K steps; episodes
    /// that reach the time limit draw over the whole episode. Costs one deterministic episode
    /// more per pair.
    #[arg(long, value_name = "K", conflicts_with = "whole_episode")]
    branch_before_end: Option<usize>,
    /// The pair kind for people (docs/results.md, "Pairs a person can judge"): branch pairs
    /// with the env's window, long enough for its effect to show (Pusher 10 steps; Humanoid 20
    /// among the last 60 before the base falls); show them with `pairs add --branch-clip`.
    /// --branch and --branch-before-end override its values.
    #[arg(long, conflicts_with = "whole_episode")]
    visible: bool,
}

impl Rollout {
    pub fn run(self) -> anyhow::Result<()> {
        let Rollout {
            env,
            data,
            policy,
            episodes,
            seed,
            out,
            threads,
            obs_layout,
            temperature,
            deterministic,
            group,
            branch,
            whole_episode,
            branch_before_end,
            visible,
        } = self;
        if let Some(d) = &data {
            pairlab::sim::models::use_data_dir(d);
        }
        let id = env;
        let preset = visible.then(|| VisibleBranch::for_env(id));
        let branch = branch.or(preset.map(|p| p.window));
        let branch_before_end = branch_before_end.or(preset.and_then(|p| p.before_end));
        let branch = match (branch, whole_episode) {
            (Some(w), _) => Some(w),
            (None, true) => None,
            (None, false) => {
                (group >= 2 && !deterministic && matches!(policy, PolicyChoice::Checkpoint(_)))
                    .then_some(DEFAULT_BRANCH_WINDOW)
            }
        };
        if obs_layout.is_some() && id != EnvId::HumanoidV5 {
            anyhow::bail!("--obs-layout applies to Humanoid-v5 only, not {id}");
        }
        let mut spec = EnvSpec::new(id);
        spec.humanoid_obs = obs_layout.unwrap_or_default();
        let config = RolloutConfig {
            spec,
            policy,
            episodes,
            seed,
            threads,
            temperature,
            deterministic,
            group,
            branch,
            branch_before_end,
        };
        let t0 = Instant::now();
        let bar = progress_bar(episodes, "episodes");
        let s = rollout_to_file(&config, &out, |n| bar.set_position(n as u64))
            .with_context(|| format!("rollout of {id} into {}", out.display()))?;
        bar.finish_and_clear();
        let secs = t0.elapsed().as_secs_f64();
        say!(
            "{id}: {} episodes, {} steps in {secs:.2} s ({:.0} steps/s)",
            s.episodes,
            s.steps,
            s.steps as f64 / secs
        );
        if s.mean_return.is_nan() {
            say!(
                "no rewards ({id} is a registered model); mean length {:.1}; truncated {}",
                s.mean_length,
                s.truncated
            );
            return Ok(());
        }
        say!(
            "return mean {:.3} ± {:.3} (min {:.3}, max {:.3}); mean length {:.1}; terminated {}, truncated {}",
            s.mean_return,
            s.std_return,
            s.min_return,
            s.max_return,
            s.mean_length,
            s.terminated,
            s.truncated
        );
        if let Some(w) = branch {
            say!(
                "branch pairs: the policy's mean except {w} sampled step{} per episode at T={temperature}{} (--whole-episode: the paper's pairs)",
                if w == 1 { "" } else { "s" },
                match branch_before_end {
                    Some(k) => format!(", within the last {k} steps where the mean policy falls"),
                    None => String::new(),
                }
            );
        }
        say!("wrote {}", out.display());
        Ok(())
    }
}

fn parse_layout(s: &str) -> Result<HumanoidObs, String> {
    match s {
        "v5-348" | "348" => Ok(HumanoidObs::V5),
        "v4-376" | "376" => Ok(HumanoidObs::V4),
        other => Err(format!("unknown layout {other:?}: use v5-348 or v4-376")),
    }
}

#[derive(Args)]
pub struct Render {
    /// A trajectory file written by `pairlab rollout`.
    trajectories: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// task (framed for labeling; the default), gymnasium (Gymnasium's fixed view, the parity
    /// reference) or track (follows the torso).
    #[arg(long)]
    camera: Option<Camera>,
    /// gymnasium (Gymnasium's exact look) or fast (no shadows, reflections or MSAA; default).
    #[arg(long)]
    preset: Option<Preset>,
    #[arg(long)]
    width: Option<u32>,
    #[arg(long)]
    height: Option<u32>,
    /// Render threads (default: all cores), each with its own OSMesa context.
    #[arg(long)]
    threads: Option<usize>,
    /// A data dir whose registered models the trajectories may be of.
    #[arg(long, env = "PAIRLAB_DATA")]
    data: Option<PathBuf>,
}

impl Render {
    pub fn run(self) -> anyhow::Result<()> {
        if let Some(d) = &self.data {
            pairlab::sim::models::use_data_dir(d);
        }
        let Render {
            data: _,
            trajectories,
            out,
            camera,
            preset,
            width,
            height,
            threads,
        } = self;
        let trajs = read_file(&trajectories)?;
        if trajs.is_empty() {
            anyhow::bail!("{} holds no trajectories", trajectories.display());
        }
        let threads =
            threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        let choice = RenderChoice {
            camera,
            preset,
            width,
            height,
        };
        let bar = progress_bar(trajs.len(), "videos");
        let t0 = Instant::now();
        let prefix = trajectories
            .file_stem()
            .map_or_else(|| "traj".into(), |s| s.to_string_lossy().into_owned())
            + "-";
        let videos = render_all(&trajs, None, &out, &prefix, choice, threads, &|n| {
            bar.set_position(n as u64)
        })
        .with_context(|| format!("rendering {}", trajectories.display()))?;
        bar.finish_and_clear();
        let secs = t0.elapsed().as_secs_f64();
        let frames: usize = videos.iter().map(|v| v.frames).sum();
        let index = out.join(format!("{prefix}index.json"));
        let tmp = index.with_extension("json.partial");
        std::fs::write(&tmp, serde_json::to_vec_pretty(&videos)?)
            .and_then(|_| std::fs::rename(&tmp, &index))
            .with_context(|| format!("writing {}", index.display()))?;
        say!(
            "{} videos, {frames} frames in {secs:.2} s ({:.1} frames/s, {threads} threads)",
            videos.len(),
            frames as f64 / secs
        );
        say!("wrote {} and {}", out.display(), index.display());
        Ok(())
    }
}

#[derive(Subcommand)]
pub enum Label {
    /// Synthetic labels: of each pair (lines 2k, 2k+1 of a `rollout --group 2` file), the
    /// higher return is chosen; equal returns are ties.
    Synthetic {
        #[arg(long)]
        trajectories: PathBuf,
        /// Preference file to write (JSON lines, docs/formats.md).
        #[arg(long)]
        out: PathBuf,
        /// return (the paper's), or task: the return with the injected noise's own control
        /// cost added back, so the noise's size does not decide the label.
        #[arg(long, default_value = "return")]
        score: Score,
    },
}

impl Label {
    pub fn run(self) -> anyhow::Result<()> {
        let Label::Synthetic {
            trajectories,
            out,
            score,
        } = self;
        let n = label_synthetic(&trajectories, &out, score)
            .with_context(|| format!("labeling {}", trajectories.display()))?;
        let by = match score {
            Score::Return => "return",
            Score::Task => "return without the noise's own control cost",
        };
        say!("{n} pairs labeled by {by}; wrote {}", out.display());
        Ok(())
    }
}

#[derive(Subcommand)]
pub enum Import {
    /// A Minari dataset directory (HDF5 backend: DIR/data/main_data.hdf5 and metadata.json).
    Minari {
        dataset: PathBuf,
        /// Trajectory file to write (JSON lines, docs/formats.md), or a folder to write
        /// `trajectories.jsonl` into.
        #[arg(long)]
        out: PathBuf,
    },
}

impl Import {
    pub fn run(self) -> anyhow::Result<()> {
        let Import::Minari { dataset, out } = self;
        // The shape is `--out <dir>`: a folder (existing, or named with a trailing
        // slash or without an extension) gets `trajectories.jsonl` inside it.
        let out = if out.is_dir()
            || out.as_os_str().to_string_lossy().ends_with('/')
            || out.extension().is_none()
        {
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            out.join("trajectories.jsonl")
        } else {
            out
        };
        let t0 = Instant::now();
        let bar = progress_bar(0, "episodes");
        let s = import_to_file(&dataset, &out, |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        })
        .with_context(|| format!("importing the Minari dataset {}", dataset.display()))?;
        bar.finish_and_clear();
        say!(
            "{}: {} episodes of {}, {} steps ({} states replayed, {} from infos) in {:.2} s",
            s.dataset_id,
            s.episodes,
            s.env.id,
            s.steps,
            s.replayed,
            s.episodes - s.replayed,
            t0.elapsed().as_secs_f64()
        );
        say!("wrote {}", out.display());
        Ok(())
    }
}

#[derive(Args)]
pub struct Envs {}

impl Envs {
    pub fn run(self) -> anyhow::Result<()> {
        for id in EnvId::ALL {
            let env = EnvSpec::new(id).build()?;
            let space = match env.action_space() {
                ActionSpace::Box { low, high } => format!(
                    "Box({} float32, [{}, {}])",
                    low.len(),
                    low.iter().copied().fold(f32::INFINITY, f32::min),
                    high.iter().copied().fold(f32::NEG_INFINITY, f32::max)
                ),
                ActionSpace::Discrete(n) => format!("Discrete({n})"),
            };
            say!(
                "{id:12} obs {:3}  action {space:28} dt {:.3}  max steps {:4}  reward terms [{}]",
                env.obs_dim(),
                env.dt(),
                env.max_episode_steps(),
                env.reward_terms().join(", ")
            );
        }
        Ok(())
    }
}

#[derive(Args)]
pub struct Convert {
    /// The trajectory file to read (Parquet or JSON lines, told apart by its content).
    pub input: PathBuf,
    /// The file to write: its extension picks the format (`.parquet` or `.jsonl`).
    pub output: PathBuf,
}

impl Convert {
    pub fn run(self) -> anyhow::Result<()> {
        use pairlab::data::trajectory::{TrajectoryReader, TrajectoryWriter};
        let same = match (
            std::fs::canonicalize(&self.input),
            std::fs::canonicalize(&self.output),
        ) {
            (Ok(a), Ok(b)) => a == b,
            _ => false,
        };
        anyhow::ensure!(
            !same,
            "{} is both the input and the output: write to another file",
            self.input.display()
        );
        let t0 = Instant::now();
        let mut w = TrajectoryWriter::create(&self.output)?;
        let (mut n, mut steps) = (0usize, 0usize);
        for t in TrajectoryReader::open(&self.input)? {
            let t = t?;
            w.write(&t)?;
            n += 1;
            steps += t.len();
        }
        w.finish()?;
        let size = |p: &PathBuf| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
        say!(
            "{}",
            serde_json::json!({
                "trajectories": n,
                "steps": steps,
                "input_bytes": size(&self.input),
                "output_bytes": size(&self.output),
                "seconds": t0.elapsed().as_secs_f64(),
            })
        );
        Ok(())
    }
}
