//! `train bc|dpo|ppo|sac` and `eval`: each flattens its algorithm's config from
//! [`pairlab::learn`], so the flags' defaults are the library's.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{ArgMatches, Args, Subcommand};

use pairlab::data::prefs::load_pairs;
use pairlab::data::trajectory::read_file;
use pairlab::learn::bc::{BcConfig, train_bc};
use pairlab::learn::dpo::{DpoConfig, train_dpo};
use pairlab::learn::eval::{EvalConfig, evaluate, paired};
use pairlab::learn::ppo::{PpoConfig, train_ppo};
use pairlab::learn::sac::{SacConfig, train_sac};
use pairlab::sim::{EnvId, EnvSpec};

use crate::{log_line, progress_bar, say};

#[derive(Subcommand)]
pub enum Train {
    /// PPO from scratch with Stable-Baselines3's defaults (the paper's baseline).
    Ppo(Ppo),
    /// Soft Actor-Critic from scratch with SB3's MuJoCo defaults, resumable bit for bit.
    Sac(Sac),
    /// Carry a SAC run to another machine: its newest resume state with the replay buffer as
    /// the actions that rebuild it (tens of MB instead of GB), for `train sac --resume` there.
    SacCarry(SacCarry),
    /// DPO fine-tuning of a policy checkpoint on preference pairs.
    Dpo(Dpo),
    /// Behaviour cloning of a Gaussian MLP or GRU on demonstrations (pairlab trajectory files).
    Bc(Bc),
}

impl Train {
    /// `given`: the subcommand's matches, for `dpo --paper` (which flags were given).
    pub fn run(self, given: Option<&ArgMatches>) -> anyhow::Result<()> {
        match self {
            Train::Ppo(a) => a.run(),
            Train::Sac(a) => a.run(),
            Train::SacCarry(a) => a.run(),
            Train::Dpo(a) => a.run(given),
            Train::Bc(a) => a.run(),
        }
    }
}

#[derive(Args)]
pub struct Bc {
    /// Trajectory file(s) (JSON lines, as `pairlab rollout` writes them).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Checkpoint directory to write.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    config: BcConfig,
}

impl Bc {
    fn run(self) -> anyhow::Result<()> {
        let Bc { data, out, config } = self;
        let config = &config;
        let mut demos = Vec::new();
        for f in &data {
            demos.extend(read_file(f)?);
        }
        let epochs = config.epochs;
        let bar = progress_bar(epochs, "epochs");
        let t0 = Instant::now();
        let (net, history) = train_bc(&demos, config, |e| {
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
        Ok(())
    }
}

#[derive(Args)]
pub struct Dpo {
    /// Preference file (JSON lines, docs/formats.md).
    #[arg(long)]
    prefs: PathBuf,
    /// The base policy checkpoint (e.g. from `train bc`); also the frozen reference.
    #[arg(long)]
    base: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// The paper's settings as the starting point: ref-free, beta 0.3, lr 5e-6, batch 1,
    /// summed log-likelihoods, no KL (flags given beside it still override them).
    #[arg(long)]
    paper: bool,
    #[command(flatten)]
    dpo: DpoConfig,
    #[arg(long)]
    threads: Option<usize>,
}

impl Dpo {
    fn run(self, given: Option<&ArgMatches>) -> anyhow::Result<()> {
        let Dpo {
            prefs,
            base,
            out,
            paper,
            dpo,
            threads,
        } = self;
        let config = if paper {
            dpo.over(DpoConfig::paper(), |id| {
                given.is_some_and(|m| {
                    m.value_source(id) == Some(clap::parser::ValueSource::CommandLine)
                })
            })?
        } else {
            dpo
        };
        // Before the pairs are read: a bad setting is named at once, as training names it.
        config
            .validate()
            .map_err(|e| pairlab::learn::dpo::DpoError::Setting(e.0))?;
        let pairs = load_pairs(&prefs)?;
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
                "config": config,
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
        Ok(())
    }
}

#[derive(Args)]
pub struct Ppo {
    #[arg(long)]
    env: EnvId,
    /// Output directory: metrics.json and the actor as a policy checkpoint (Gaussian for Box
    /// envs, categorical for Discrete ones).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    config: PpoConfig,
    /// Deterministic evaluation episodes at the end (seeds 1000000..).
    #[arg(long, default_value_t = 20)]
    eval_episodes: usize,
}

impl Ppo {
    fn run(self) -> anyhow::Result<()> {
        let Ppo {
            env,
            out,
            config,
            eval_episodes,
        } = self;
        let config = &config;
        let spec = EnvSpec::new(env);
        let steps = config.steps;
        let bar = progress_bar(steps, "steps");
        let t0 = Instant::now();
        let result = train_ppo(spec, config, |u| {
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
        result
            .policy
            .save(&out)
            .with_context(|| format!("writing the checkpoint {}", out.display()))?;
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
                "eval_returns": returns,
                "checkpoint": out.display().to_string(),
                "policy": result.policy.config().arch,
            })
        );
        Ok(())
    }
}

#[derive(Args)]
pub struct SacCarry {
    /// The run (a `train sac --out` directory with a resume state and its buffer).
    #[arg(long)]
    run: PathBuf,
    /// The carried state to write (replaced whole): copy it into another run's `resume/` and
    /// pass `--resume` there.
    #[arg(long)]
    out: PathBuf,
}

impl SacCarry {
    fn run(self) -> anyhow::Result<()> {
        let s = pairlab::learn::sac::carry(&self.run, &self.out).with_context(|| {
            format!(
                "carrying {} into {}",
                self.run.display(),
                self.out.display()
            )
        })?;
        say!("{}", serde_json::to_string(&s)?);
        Ok(())
    }
}

#[derive(Args)]
pub struct Sac {
    #[arg(long)]
    env: EnvId,
    /// Output directory: the deterministic actor as a policy checkpoint, metrics.json, and
    /// the resume state in resume/.
    #[arg(long)]
    out: PathBuf,
    /// Continue the run whose resume state is in --out.
    #[arg(long)]
    resume: bool,
    #[command(flatten)]
    config: SacConfig,
    /// Deterministic evaluation episodes at the end (seeds 1000000..).
    #[arg(long, default_value_t = 10)]
    eval_episodes: usize,
}

impl Sac {
    fn run(self) -> anyhow::Result<()> {
        let Sac {
            env,
            out,
            resume,
            config,
            eval_episodes,
        } = self;
        let config = &config;
        let spec = EnvSpec::new(env);
        let steps = config.total_steps;
        let bar = progress_bar(steps, "steps");
        let result = train_sac(spec, config, &out, resume, |l| {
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
                evaluate(&out, &EvalConfig::greedy(eval_episodes, 1_000_000))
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
                "rebuilt": result.rebuilt,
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
        Ok(())
    }
}

#[derive(Args)]
pub struct Eval {
    #[arg(long)]
    checkpoint: PathBuf,
    #[command(flatten)]
    eval: EvalConfig,
    /// One JSON object on stdout instead of text.
    #[arg(long)]
    json: bool,
    /// Also evaluate this checkpoint on the same seeds and report the paired difference
    /// (checkpoint minus this one): mean, 95% CI, win rate.
    #[arg(long)]
    against: Option<PathBuf>,
}

impl Eval {
    pub fn run(self) -> anyhow::Result<()> {
        let Eval {
            checkpoint,
            eval,
            json,
            against,
        } = self;
        let s = evaluate(&checkpoint, &eval)
            .with_context(|| format!("evaluating {}", checkpoint.display()))?;
        let compared = match &against {
            Some(b) => {
                let base =
                    evaluate(b, &eval).with_context(|| format!("evaluating {}", b.display()))?;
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
                if !eval.deterministic {
                    format!("sampled at T={}", eval.temperature)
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
        Ok(())
    }
}
