use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};

use pairlab::rollout::{PolicyChoice, RolloutConfig, rollout_to_file};
use pairlab::sim::{ActionSpace, EnvId, EnvSpec, HumanoidObs};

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
    },
    /// List the environments with their spaces and limits.
    Envs,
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

fn parse_layout(s: &str) -> Result<HumanoidObs, String> {
    match s {
        "v5-348" | "348" => Ok(HumanoidObs::V5),
        "v4-376" | "376" => Ok(HumanoidObs::V4),
        other => Err(format!("unknown layout {other:?}: use v5-348 or v4-376")),
    }
}

fn main() -> std::process::ExitCode {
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
        Command::Rollout {
            env,
            policy,
            episodes,
            seed,
            out,
            threads,
            obs_layout,
        } => {
            let id: EnvId = env.parse()?;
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
            };
            let t0 = Instant::now();
            let s = rollout_to_file(&config, &out)
                .with_context(|| format!("rollout of {id} into {}", out.display()))?;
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
