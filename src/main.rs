use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};

use pairlab::data::minari::import_to_jsonl;
use pairlab::data::prefs::{Score, label_synthetic, load_pairs};
use pairlab::data::trajectory::read_jsonl;
use pairlab::learn::bc::{BcArch, BcConfig, train_bc};
use pairlab::learn::dpo::{DpoConfig, DpoLoss, Variant, train_dpo};
use pairlab::learn::eval::{evaluate, paired};
use pairlab::learn::ppo::{PpoConfig, train_ppo};
use pairlab::learn::sac::{SacConfig, train_sac};
use pairlab::render::job::{RenderChoice, render_all};
use pairlab::render::{Camera, Preset};
use pairlab::rollout::{DEFAULT_BRANCH_WINDOW, PolicyChoice, RolloutConfig, rollout_to_file};
use pairlab::sim::{ActionSpace, EnvId, EnvSpec, HumanoidObs};

mod server_cli;

// glibc hands large freed blocks back to the OS, and candle's many short-lived tensors then
// page-fault on every reuse; mimalloc keeps them (PPO on CartPole: sys time 15 s -> ~0).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// pairlab: human preferences in, better robot policies out.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run episodes and write them as JSON lines (one trajectory per line).
    Rollout {
        /// Pusher-v5, Humanoid-v5 or CartPole-v1.
        #[arg(long)]
        env: String,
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
    },
    /// Render trajectories into videos (H.264 MP4 at the env's real-time rate) and posters.
    Render {
        /// A trajectory file written by `pairlab rollout`.
        trajectories: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// gymnasium (Gymnasium's fixed view) or track (follows the torso; Humanoid's default).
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
    },
    /// Label preference pairs.
    Label {
        #[command(subcommand)]
        how: Label,
    },
    /// Train a policy.
    Train {
        #[command(subcommand)]
        what: Train,
    },
    /// Evaluate a policy checkpoint: return mean, std and 95% CI over episodes.
    Eval {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long, default_value_t = 20)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Act with the mean (default); --sampled draws actions at --temperature.
        #[arg(long)]
        sampled: bool,
        #[arg(long, default_value_t = 1.0)]
        temperature: f32,
        #[arg(long)]
        threads: Option<usize>,
        /// One JSON object on stdout instead of text.
        #[arg(long)]
        json: bool,
        /// Also evaluate this checkpoint on the same seeds and report the paired difference
        /// (checkpoint minus this one): mean, 95% CI, win rate.
        #[arg(long)]
        against: Option<PathBuf>,
    },
    /// List the environments with their spaces and limits.
    Envs,
    /// Run the labeling server (pages, videos, REST API).
    Serve(server_cli::ServeArgs),
    /// Add pairs to a project.
    Pairs {
        #[command(subcommand)]
        how: server_cli::PairsCmd,
    },
    /// Manage labelers.
    Labeler {
        #[command(subcommand)]
        how: server_cli::LabelerCmd,
    },
    /// Run queued jobs from a project's database (beside or instead of the server's workers).
    Worker(server_cli::WorkerArgs),
    /// Manage API tokens.
    Token {
        #[command(subcommand)]
        how: server_cli::TokenCmd,
    },
    /// Import a dataset into a pairlab trajectory file.
    Import {
        #[command(subcommand)]
        from: Import,
    },
}

#[derive(Subcommand)]
enum Import {
    /// A Minari dataset directory (HDF5 backend: DIR/data/main_data.hdf5 and metadata.json).
    Minari {
        dataset: PathBuf,
        /// Trajectory file to write (JSON lines, docs/formats.md), or a folder to write
        /// `trajectories.jsonl` into.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum Label {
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

#[derive(Subcommand)]
enum Train {
    /// PPO from scratch with Stable-Baselines3's defaults (the paper's baseline).
    Ppo {
        #[arg(long)]
        env: String,
        /// Environment steps in total.
        #[arg(long, default_value_t = 100_000)]
        steps: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output directory: metrics.json, and for Box envs the actor as a policy checkpoint.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1)]
        n_envs: usize,
        #[arg(long, default_value_t = 2048)]
        n_steps: usize,
        #[arg(long, default_value_t = 64)]
        batch: usize,
        #[arg(long, default_value_t = 10)]
        epochs: usize,
        #[arg(long, default_value_t = 3e-4)]
        lr: f64,
        #[arg(long, default_value_t = 0.0)]
        ent_coef: f64,
        /// Deterministic evaluation episodes at the end.
        #[arg(long, default_value_t = 20)]
        eval_episodes: usize,
    },
    /// Soft Actor-Critic from scratch with SB3's MuJoCo defaults, resumable bit for bit.
    Sac {
        #[arg(long)]
        env: String,
        /// Environment steps in total (a resumed run goes on until this count).
        #[arg(long, default_value_t = SacConfig::default().total_steps)]
        steps: usize,
        #[arg(long, default_value_t = SacConfig::default().seed)]
        seed: u64,
        /// Output directory: the deterministic actor as a policy checkpoint, metrics.json, and
        /// the resume state in resume/.
        #[arg(long)]
        out: PathBuf,
        /// Continue the run whose resume state is in --out.
        #[arg(long)]
        resume: bool,
        /// Write the resume state and the current policy every this many steps (0: at the end).
        #[arg(long, default_value_t = SacConfig::default().checkpoint_every)]
        checkpoint_every: usize,
        /// A progress line every this many steps.
        #[arg(long, default_value_t = SacConfig::default().log_every)]
        log_every: usize,
        /// Replay buffer capacity (transitions).
        #[arg(long, default_value_t = SacConfig::default().buffer_size)]
        buffer_size: usize,
        /// Uniformly random steps before learning starts.
        #[arg(long, default_value_t = SacConfig::default().learning_starts)]
        learning_starts: usize,
        #[arg(long, default_value_t = SacConfig::default().batch)]
        batch: usize,
        #[arg(long, default_value_t = SacConfig::default().lr)]
        lr: f64,
        #[arg(long, default_value_t = SacConfig::default().gamma)]
        gamma: f64,
        #[arg(long, default_value_t = SacConfig::default().tau)]
        tau: f64,
        /// Gradient steps per env step.
        #[arg(long, default_value_t = SacConfig::default().utd)]
        utd: usize,
        /// Hidden widths of actor and critics, comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = SacConfig::default().hidden)]
        hidden: Vec<usize>,
        /// Deterministic evaluation episodes at the end (seeds 1000000..).
        #[arg(long, default_value_t = 10)]
        eval_episodes: usize,
    },
    /// DPO fine-tuning of a policy checkpoint on preference pairs.
    Dpo {
        /// Preference file (JSON lines, docs/formats.md).
        #[arg(long)]
        prefs: PathBuf,
        /// The base policy checkpoint (e.g. from `train bc`); also the frozen reference.
        #[arg(long)]
        base: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// The paper's settings as the starting point: ref-free, beta 0.3, lr 5e-6, batch 1,
        /// summed log-likelihoods, no KL (the flags below still override them).
        #[arg(long)]
        paper: bool,
        /// ref, ref-free (the paper's) or regularized (ref-free + lambda * KL to the base)
        /// [default: regularized].
        #[arg(long)]
        variant: Option<Variant>,
        /// Inverse temperature of the preference model [default: 1; --paper: 0.3].
        #[arg(long)]
        beta: Option<f64>,
        /// Adam learning rate [default: 1e-5; --paper: 5e-6].
        #[arg(long)]
        lr: Option<f64>,
        /// [default: 10]
        #[arg(long)]
        epochs: Option<usize>,
        /// Pairs per optimizer step [default: 64; --paper: 1].
        #[arg(long)]
        batch: Option<usize>,
        /// KL weight of the regularized variant, on the margin's scale: the loss adds
        /// lambda * beta * KL over each trajectory, weighted as its log-likelihood [default: 10].
        #[arg(long)]
        lambda: Option<f64>,
        /// sigmoid (DPO) or ipo (a bounded squared loss on the margin) [default: sigmoid].
        #[arg(long)]
        loss: Option<DpoLoss>,
        /// Summed log-likelihoods, as the paper (default: per step, each trajectory's mean
        /// over its counted steps).
        #[arg(long)]
        summed: bool,
        /// Train the log-std too (default: frozen at the base's).
        #[arg(long)]
        train_log_std: bool,
        /// In branch pairs count every step, not only the noise window's.
        #[arg(long)]
        all_steps: bool,
        #[arg(long, default_value_t = DpoConfig::default().val_frac)]
        val_frac: f64,
        /// Evaluation episodes after each epoch, on seeds --eval-seed..; the best epoch (0: the
        /// base) is kept. 0: no evaluation, the last epoch is kept.
        #[arg(long, default_value_t = DpoConfig::default().eval_episodes)]
        eval_episodes: usize,
        /// First seed of the selection episodes (keep apart from final-evaluation seeds).
        #[arg(long, default_value_t = DpoConfig::default().eval_seed)]
        eval_seed: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Behaviour cloning of a Gaussian MLP on demonstrations (pairlab trajectory files).
    Bc {
        /// Trajectory file(s) (JSON lines, as `pairlab rollout` writes them).
        #[arg(long, required = true, num_args = 1..)]
        data: Vec<PathBuf>,
        /// Checkpoint directory to write.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 20)]
        epochs: usize,
        /// Windows per batch.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Steps per window.
        #[arg(long, default_value_t = 32)]
        window: usize,
        #[arg(long, default_value_t = 3e-3)]
        lr: f64,
        #[arg(long, default_value_t = 0.1)]
        val_frac: f64,
        /// Hidden layer widths of the MLP, comma-separated.
        #[arg(long, default_value = "256,256", value_delimiter = ',')]
        hidden: Vec<usize>,
        /// mlp (Gaussian MLP, the paper's Pusher model) or gru (Gaussian GRU, its Humanoid model).
        #[arg(long, default_value = "mlp")]
        arch: BcArch,
        /// GRU units.
        #[arg(long, default_value_t = 256)]
        gru_hidden: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// `println!` that stops quietly when stdout is closed (`pairlab ... | head -1`) instead of
/// panicking on the broken pipe.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write;
        if writeln!(std::io::stdout(), $($arg)*).is_err() {
            std::process::exit(0);
        }
    }};
}

/// A line of progress: above the bar on a terminal, plain stderr otherwise.
fn log_line(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// A progress bar on stderr (drawn only when stderr is a terminal).
fn progress_bar(len: usize, what: &str) -> indicatif::ProgressBar {
    indicatif::ProgressBar::new(len as u64).with_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{pos}}/{{len}} {what} [{{elapsed_precise}}] {{wide_bar}} eta {{eta}}"
        ))
        .expect("valid template"),
    )
}

fn parse_layout(s: &str) -> Result<HumanoidObs, String> {
    match s {
        "v5-348" | "348" => Ok(HumanoidObs::V5),
        "v4-376" | "376" => Ok(HumanoidObs::V4),
        other => Err(format!("unknown layout {other:?}: use v5-348 or v4-376")),
    }
}

fn main() -> std::process::ExitCode {
    // candle splits its CPU ops over RAYON_NUM_THREADS threads (default: all cores); on this
    // project's small networks the hand-offs cost more than they save (PPO on CartPole: 3.5k ->
    // 10.9k steps/s with one thread). Rollouts and rendering use pools and threads of their own.
    // A user's own RAYON_NUM_THREADS wins.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: the process is still single-threaded here.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // One line with the whole cause chain; no backtrace, whatever RUST_BACKTRACE says.
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Serve(a) => server_cli::serve(a)?,
        Command::Pairs { how } => server_cli::pairs(how)?,
        Command::Labeler { how } => server_cli::labeler(how)?,
        Command::Token { how } => server_cli::token(how)?,
        Command::Worker(a) => server_cli::worker(a)?,
        Command::Rollout {
            env,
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
        } => {
            let id: EnvId = env.parse()?;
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
                    "branch pairs: the policy's mean except {w} sampled step{} per episode at T={temperature} (--whole-episode: the paper's pairs)",
                    if w == 1 { "" } else { "s" }
                );
            }
            say!("wrote {}", out.display());
        }
        Command::Render {
            trajectories,
            out,
            camera,
            preset,
            width,
            height,
            threads,
        } => {
            let trajs = read_jsonl(&trajectories)?;
            if trajs.is_empty() {
                anyhow::bail!("{} holds no trajectories", trajectories.display());
            }
            let threads = threads
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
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
            let videos = render_all(&trajs, &out, &prefix, choice, threads, &|n| {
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
        }
        Command::Train {
            what:
                Train::Bc {
                    data,
                    out,
                    epochs,
                    batch,
                    window,
                    lr,
                    val_frac,
                    hidden,
                    arch,
                    gru_hidden,
                    seed,
                },
        } => {
            let mut demos = Vec::new();
            for f in &data {
                demos.extend(read_jsonl(f)?);
            }
            let config = BcConfig {
                batch,
                window,
                lr,
                epochs,
                val_frac,
                hidden,
                arch,
                gru_hidden,
                seed,
                ..BcConfig::default()
            };
            let bar = progress_bar(epochs, "epochs");
            let t0 = Instant::now();
            let (net, history) = train_bc(&demos, &config, |e| {
                bar.set_position(e.epoch as u64);
                log_line(
                    &bar,
                    format!(
                        "epoch {:3}  train nll {:9.4}  val nll {}",
                        e.epoch,
                        e.train_nll,
                        e.val_nll.map_or("-".into(), |v| format!("{v:9.4}"))
                    ),
                );
                std::ops::ControlFlow::Continue(())
            })?;
            bar.finish_and_clear();
            net.save(&out)
                .with_context(|| format!("writing the checkpoint {}", out.display()))?;
            let summary = serde_json::json!({
                "checkpoint": out.display().to_string(),
                "env_id": net.config().env_id,
                "episodes": demos.len(),
                "epochs": history.len(),
                "seconds": t0.elapsed().as_secs_f64(),
                "final_train_nll": history.last().map(|h| h.train_nll),
                "final_val_nll": history.last().and_then(|h| h.val_nll),
            });
            say!("{summary}");
        }
        Command::Label {
            how:
                Label::Synthetic {
                    trajectories,
                    out,
                    score,
                },
        } => {
            let n = label_synthetic(&trajectories, &out, score)
                .with_context(|| format!("labeling {}", trajectories.display()))?;
            let by = match score {
                Score::Return => "return",
                Score::Task => "return without the noise's own control cost",
            };
            say!("{n} pairs labeled by {by}; wrote {}", out.display());
        }
        Command::Train {
            what:
                Train::Dpo {
                    prefs,
                    base,
                    out,
                    paper,
                    variant,
                    beta,
                    lr,
                    epochs,
                    batch,
                    lambda,
                    loss,
                    summed,
                    train_log_std,
                    all_steps,
                    val_frac,
                    eval_episodes,
                    eval_seed,
                    seed,
                    threads,
                },
        } => {
            let pairs = load_pairs(&prefs)?;
            let mut config = if paper {
                DpoConfig::paper()
            } else {
                DpoConfig::default()
            };
            config.variant = variant.unwrap_or(config.variant);
            config.beta = beta.unwrap_or(config.beta);
            config.lr = lr.unwrap_or(config.lr);
            config.epochs = epochs.unwrap_or(config.epochs);
            config.batch = batch.unwrap_or(config.batch);
            config.lambda = lambda.unwrap_or(config.lambda);
            config.loss = loss.unwrap_or(config.loss);
            config.length_norm &= !summed;
            config.train_log_std |= train_log_std;
            config.window_only &= !all_steps;
            config.val_frac = val_frac;
            config.eval_episodes = eval_episodes;
            config.eval_seed = eval_seed;
            config.seed = seed;
            let (variant, epochs) = (config.variant, config.epochs);
            let bar = progress_bar(epochs, "epochs");
            let t0 = Instant::now();
            let (net, history, best) = train_dpo(&base, &pairs, &config, threads, |e| {
                bar.set_position(e.epoch as u64);
                let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.4}"));
                log_line(
                    &bar,
                    format!(
                        "epoch {:3}  train loss {:.4}  val loss {}  val acc {}  val margin {}  eval return {}",
                        e.epoch,
                        e.train_loss,
                        f(e.val_loss),
                        f(e.val_accuracy),
                        f(e.val_margin),
                        f(e.eval.as_ref().map(|x| x.mean_return))
                    ),
                );
                std::ops::ControlFlow::Continue(())
            })?;
            bar.finish_and_clear();
            net.save(&out)
                .with_context(|| format!("writing the checkpoint {}", out.display()))?;
            let metrics = out.join("metrics.json");
            std::fs::write(&metrics, serde_json::to_vec_pretty(&history)?)
                .with_context(|| format!("writing {}", metrics.display()))?;
            let b = history
                .iter()
                .find(|h| h.epoch == best)
                .expect("the kept epoch is in the history");
            let base_eval = history[0].eval.as_ref().map(|e| e.mean_return);
            say!(
                "{}",
                serde_json::json!({
                    "checkpoint": out.display().to_string(),
                    "variant": variant,
                    "pairs": pairs.len(),
                    "epochs": epochs,
                    "best_epoch": best,
                    "best_eval_return": b.eval.as_ref().map(|e| e.mean_return),
                    "base_eval_return": base_eval,
                    "best_val_loss": b.val_loss,
                    "best_val_accuracy": b.val_accuracy,
                    "seconds": t0.elapsed().as_secs_f64(),
                })
            );
        }
        Command::Train {
            what:
                Train::Ppo {
                    env,
                    steps,
                    seed,
                    out,
                    n_envs,
                    n_steps,
                    batch,
                    epochs,
                    lr,
                    ent_coef,
                    eval_episodes,
                },
        } => {
            let spec = EnvSpec::new(env.parse()?);
            let config = PpoConfig {
                total_steps: steps,
                n_envs,
                n_steps,
                batch,
                epochs,
                lr,
                ent_coef,
                seed,
                ..PpoConfig::default()
            };
            let bar = progress_bar(steps, "steps");
            let t0 = Instant::now();
            let result = train_ppo(spec, &config, |u| {
                bar.set_position(u.steps as u64);
                log_line(
                    &bar,
                    format!(
                        "update {:4}  steps {:8}  episode return {}  ({} episodes)  kl {:.4}  clip {:.3}  {:.0} steps/s",
                        u.update,
                        u.steps,
                        u.mean_episode_return
                            .map_or("-".into(), |r| format!("{r:9.2}")),
                        u.episodes,
                        u.approx_kl,
                        u.clip_fraction,
                        u.steps_per_second
                    ),
                );
                std::ops::ControlFlow::Continue(())
            })?;
            bar.finish_and_clear();
            let secs = t0.elapsed().as_secs_f64();
            let returns = result.evaluate(eval_episodes, 1_000_000)?;
            let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            if let Some(policy) = &result.policy {
                policy.save(&out)?;
            }
            std::fs::write(
                out.join("metrics.json"),
                serde_json::to_vec_pretty(&result.history)?,
            )
            .with_context(|| format!("writing {}", out.display()))?;
            say!(
                "{}",
                serde_json::json!({
                    "env_id": spec.id,
                    "steps": result.history.last().map(|u| u.steps),
                    "seconds": secs,
                    "steps_per_second": result.history.last().map(|u| u.steps_per_second),
                    "eval_episodes": returns.len(),
                    "eval_mean_return": mean,
                    "checkpoint": result.policy.as_ref().map(|_| out.display().to_string()),
                })
            );
        }
        Command::Train {
            what:
                Train::Sac {
                    env,
                    steps,
                    seed,
                    out,
                    resume,
                    checkpoint_every,
                    log_every,
                    buffer_size,
                    learning_starts,
                    batch,
                    lr,
                    gamma,
                    tau,
                    utd,
                    hidden,
                    eval_episodes,
                },
        } => {
            let spec = EnvSpec::new(env.parse()?);
            let config = SacConfig {
                total_steps: steps,
                buffer_size,
                learning_starts,
                batch,
                lr,
                gamma,
                tau,
                utd,
                hidden,
                seed,
                checkpoint_every,
                log_every,
                ..SacConfig::default()
            };
            let bar = progress_bar(steps, "steps");
            let result = train_sac(spec, &config, &out, resume, |l| {
                bar.set_position(l.steps as u64);
                let f = |v: Option<f64>, p: usize| v.map_or("-".into(), |v| format!("{v:.p$}"));
                log_line(
                    &bar,
                    format!(
                        "steps {:8}  episode return {:>9}  length {:>6}  ({} episodes)  alpha {}  q loss {}  q {}  entropy {}  {:.0} steps/s",
                        l.steps,
                        f(l.mean_episode_return, 2),
                        f(l.mean_episode_length, 1),
                        l.interval_episodes,
                        f(l.alpha, 4),
                        f(l.q_loss, 3),
                        f(l.mean_q, 2),
                        f(l.entropy, 2),
                        l.steps_per_second
                    ),
                );
                std::ops::ControlFlow::Continue(())
            })
            .with_context(|| format!("training SAC into {}", out.display()))?;
            bar.finish_and_clear();
            let eval = if eval_episodes > 0 {
                Some(
                    evaluate(&out, eval_episodes, 1_000_000, true, 1.0, None)
                        .with_context(|| format!("evaluating {}", out.display()))?,
                )
            } else {
                None
            };
            let last = result.history.last();
            say!(
                "{}",
                serde_json::json!({
                    "env_id": spec.id,
                    "steps": result.steps,
                    "resumed_from": result.resumed_from,
                    "seconds": result.seconds,
                    "steps_per_second": last.map(|l| l.steps_per_second),
                    "last_mean_episode_return": last.and_then(|l| l.mean_episode_return),
                    "eval_episodes": eval.as_ref().map_or(0, |e| e.episodes),
                    "eval_mean_return": eval.as_ref().map(|e| e.mean_return),
                    "eval_ci95": eval.as_ref().map(|e| e.ci95),
                    "eval_mean_length": eval.as_ref().map(|e| e.mean_length),
                    "checkpoint": out.display().to_string(),
                    "resume_state": out.join("resume").display().to_string(),
                })
            );
        }
        Command::Eval {
            checkpoint,
            episodes,
            seed,
            sampled,
            temperature,
            threads,
            json,
            against,
        } => {
            let s = evaluate(&checkpoint, episodes, seed, !sampled, temperature, threads)
                .with_context(|| format!("evaluating {}", checkpoint.display()))?;
            let compared = match &against {
                Some(b) => {
                    let base = evaluate(b, episodes, seed, !sampled, temperature, threads)
                        .with_context(|| format!("evaluating {}", b.display()))?;
                    let p = paired(&s, &base).map_err(anyhow::Error::msg)?;
                    Some((base, p))
                }
                None => None,
            };
            if json {
                let mut v = serde_json::to_value(&s)?;
                if let Some((base, p)) = &compared {
                    v["against"] = serde_json::json!({
                        "checkpoint": base.checkpoint,
                        "mean_return": base.mean_return,
                        "ci95": base.ci95,
                        "returns": base.returns,
                    });
                    v["paired"] = serde_json::to_value(p)?;
                }
                say!("{v}");
            } else {
                say!(
                    "{}: {} episodes ({}), return {:.3} ± {:.3} (95% CI ± {:.3}); mean length {:.1}; at time limit {:.0}%",
                    s.env_id,
                    s.episodes,
                    if sampled {
                        format!("sampled at T={temperature}")
                    } else {
                        "deterministic".into()
                    },
                    s.mean_return,
                    s.std_return,
                    s.ci95,
                    s.mean_length,
                    100.0 * s.time_limit_share
                );
                if let Some((base, p)) = &compared {
                    say!(
                        "against {}: return {:.3} (95% CI ± {:.3}); paired difference {:+.3} (95% CI ± {:.3}, {:+.2}%), wins {:.1}% of {} seeds: {}",
                        base.checkpoint,
                        base.mean_return,
                        base.ci95,
                        p.mean_diff,
                        p.ci95,
                        p.change_pct,
                        100.0 * p.win_rate,
                        p.episodes,
                        if p.significant() {
                            "the interval excludes zero"
                        } else {
                            "within noise (the interval includes zero)"
                        }
                    );
                }
            }
        }
        Command::Import {
            from: Import::Minari { dataset, out },
        } => {
            // The shape is `--out <dir>`: a folder (existing, or named with a trailing
            // slash or without an extension) gets `trajectories.jsonl` inside it.
            let out = if out.is_dir()
                || out.as_os_str().to_string_lossy().ends_with('/')
                || out.extension().is_none()
            {
                std::fs::create_dir_all(&out)
                    .with_context(|| format!("creating {}", out.display()))?;
                out.join("trajectories.jsonl")
            } else {
                out
            };
            let t0 = Instant::now();
            let bar = progress_bar(0, "episodes");
            let s = import_to_jsonl(&dataset, &out, |done, total| {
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
        }
        Command::Envs => {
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
        }
    }
    Ok(())
}
