//! Soft Actor-Critic with Stable-Baselines3's MuJoCo defaults, read top to bottom in one file
//! (as cleanrl's `sac_continuous_action.py`), resumable bit for bit.
//!
//! Actor: obs -> 256 ReLU -> 256 ReLU -> (mean, log-std) of a Gaussian over `u`, log-std clamped
//! to [-20, 2], the action `a = tanh(u)` in [-1, 1] (scaled to the env's Box bounds only when
//! stepping, `mid + half * a`), `log π(a) = log N(u) - Σ log(1 - a² + 1e-6)`. Twin critics
//! `Q(obs, a)` of the same widths with Polyak-averaged targets (tau 0.005); the entropy
//! coefficient α learned as `log α` towards `-act_dim`; γ 0.99, batch 256, Adam 3e-4 for all
//! three, a 1M replay buffer, 10k uniformly random steps first, then `utd` gradient steps per
//! env step. The target is `r + γ (1 - terminated) (min Q'(s', a') - α log π(a'|s'))`: only a
//! true termination cuts it; a time-limit truncation is stored as not terminated and bootstraps
//! from the real final observation. The update order is SB3's: α, critics, actor (on the
//! updated critics), targets. Weights start from PyTorch's `nn.Linear` law, drawn from the
//! run's seeded generator.
//!
//! **Resume state** (`<out>/resume/`, written to `resume.tmp/` and renamed): `state.json`
//! (config, counters, the generator's words, the episode in progress as its reset seed and
//! actions, the progress history and the partial log interval), `nets.safetensors` (actor,
//! critics, target critics, the three Adams' moments, `log α`) and `buffer.bin` (the filled part
//! of the replay buffer, f32 little-endian). The env's physics is not saved: the episode in
//! progress is replayed from its seed and actions, which gives back the very same MuJoCo data
//! (a state copy would not: MuJoCo's warm start and the stale positions a step leaves behind are
//! part of what the next step computes). So a run stopped and resumed ends with the same bits
//! as one that never stopped (`tests/it/sac.rs`).
//!
//! Adam is written out here (PyTorch's update, moments kept as plain f32 vectors) because
//! candle's `AdamW` does not expose its moments, and a resumed run needs them.

use std::collections::HashMap;
use std::io::{BufReader, BufWriter, Read, Write};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};

use crate::policy::{Activation, GaussianMlp, PolicyConfig, PolicyError, TanhBounds};
use crate::sim::rng::NpRandom;
use crate::sim::{Action, ActionSpace, Env, EnvSpec, SimError};

/// SAC's settings, Stable-Baselines3's MuJoCo defaults: each default is in `impl Default`
/// below; `train sac` takes its flags from here.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, clap::Args)]
#[serde(default)]
pub struct SacConfig {
    /// Environment steps in total; a resumed run goes on until this count.
    #[arg(long = "steps", default_value_t = SacConfig::default().total_steps)]
    pub total_steps: usize,
    /// Replay buffer capacity in transitions (the oldest is overwritten first).
    #[arg(long, default_value_t = SacConfig::default().buffer_size)]
    pub buffer_size: usize,
    /// Steps of uniformly random actions before the first gradient step.
    #[arg(long, default_value_t = SacConfig::default().learning_starts)]
    pub learning_starts: usize,
    /// Transitions per gradient step.
    #[arg(long, default_value_t = SacConfig::default().batch)]
    pub batch: usize,
    /// Adam's learning rate for the actor, the critics and `log α`.
    #[arg(long, default_value_t = SacConfig::default().lr)]
    pub lr: f64,
    /// Discount.
    #[arg(long, default_value_t = SacConfig::default().gamma)]
    pub gamma: f64,
    /// Polyak coefficient: `target = (1 - tau) target + tau online`, after every gradient step.
    #[arg(long, default_value_t = SacConfig::default().tau)]
    pub tau: f64,
    /// Gradient steps per env step (update-to-data ratio; SB3's `gradient_steps`).
    #[arg(long, default_value_t = SacConfig::default().utd)]
    pub utd: usize,
    /// Hidden widths of the actor and of each critic (ReLU), comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = SacConfig::default().hidden)]
    pub hidden: Vec<usize>,
    /// The entropy coefficient α at the start (SB3's `"auto_1.0"`).
    #[arg(long, default_value_t = SacConfig::default().alpha_init)]
    pub alpha_init: f64,
    /// Learn α towards the target entropy; false keeps α at `alpha_init`.
    #[arg(long, action = clap::ArgAction::Set, default_value_t = SacConfig::default().autotune)]
    pub autotune: bool,
    /// The entropy target [default: -act_dim].
    #[arg(long, allow_negative_numbers = true)]
    pub target_entropy: Option<f64>,
    /// The actor's log-std output is clamped to `[log_std_min, log_std_max]`.
    #[arg(long, allow_negative_numbers = true, default_value_t = SacConfig::default().log_std_min)]
    pub log_std_min: f64,
    #[arg(long, allow_negative_numbers = true, default_value_t = SacConfig::default().log_std_max)]
    pub log_std_max: f64,
    /// Seeds the weights, the exploration noise, the batches and the episodes' resets (episode
    /// `k` resets with `seed * 2^32 + k`).
    #[arg(long, default_value_t = SacConfig::default().seed)]
    pub seed: u64,
    /// Write the resume state (and the current policy) every this many steps; 0: at the end only.
    #[arg(long, default_value_t = SacConfig::default().checkpoint_every)]
    pub checkpoint_every: usize,
    /// A progress record every this many steps.
    #[arg(long, default_value_t = SacConfig::default().log_every)]
    pub log_every: usize,
    /// Threads a gradient step uses: with 2, the two critics' passes run side by side. The
    /// result does not depend on it.
    #[arg(long, default_value_t = SacConfig::default().threads)]
    pub threads: usize,
    /// Resuming from a carried state (a resume state without `buffer.bin`, as
    /// `scripts/humanoid_carry.sh` keeps in the repository): the steps the current policy acts
    /// to refill the empty replay buffer before gradient steps go on. Unused otherwise.
    #[arg(long, default_value_t = SacConfig::default().refill)]
    pub refill: usize,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            total_steps: 1_000_000,
            buffer_size: 1_000_000,
            learning_starts: 10_000,
            batch: 256,
            lr: 3e-4,
            gamma: 0.99,
            tau: 0.005,
            utd: 1,
            hidden: vec![256, 256],
            alpha_init: 1.0,
            autotune: true,
            target_entropy: None,
            log_std_min: -20.0,
            log_std_max: 2.0,
            seed: 0,
            checkpoint_every: 50_000,
            log_every: 5_000,
            threads: 2,
            refill: 50_000,
        }
    }
}

impl SacConfig {
    /// The settings a resumed run may change: how long it goes on, how often it saves and logs,
    /// how many threads it uses.
    fn what_matters(&self) -> SacConfig {
        SacConfig {
            total_steps: 0,
            checkpoint_every: 0,
            log_every: 0,
            threads: 0,
            refill: 0,
            ..self.clone()
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SacError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("bad setting: {0}")]
    Setting(String),
    #[error("cannot resume from {path}: {problem}")]
    Resume { path: PathBuf, problem: String },
    /// The callback asked to stop (a cancelled job).
    #[error("cancelled")]
    Cancelled,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SacError + '_ {
    move |source| SacError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Progress over the last `log_every` steps (or fewer, at the end).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SacLog {
    pub steps: usize,
    pub updates: usize,
    /// Episodes finished since the start of the run.
    pub episodes: usize,
    /// Mean return and length of the episodes that ended in this interval.
    pub mean_episode_return: Option<f64>,
    pub mean_episode_length: Option<f64>,
    pub interval_episodes: usize,
    /// Means over this interval's gradient steps (`None` before learning starts).
    pub q_loss: Option<f64>,
    pub actor_loss: Option<f64>,
    pub alpha: Option<f64>,
    /// `-mean log π` of the batch's actions.
    pub entropy: Option<f64>,
    pub mean_q: Option<f64>,
    /// This process's env steps per second over the interval (with updates).
    pub steps_per_second: f64,
}

impl SacLog {
    /// The record without its timing, which no two runs share.
    pub fn untimed(&self) -> SacLog {
        SacLog {
            steps_per_second: 0.0,
            ..self.clone()
        }
    }
}

/// What a run returns: the deterministic actor as a policy checkpoint and the history.
pub struct SacResult {
    pub policy: GaussianMlp,
    pub history: Vec<SacLog>,
    pub steps: usize,
    /// Wall seconds of every sitting together.
    pub seconds: f64,
    /// The step this process started from (0 unless resumed).
    pub resumed_from: usize,
    /// What a resume from a carried state ([`carry`]) rebuilt of the replay buffer.
    pub rebuilt: Option<Rebuilt>,
}

// ---------------------------------------------------------------------------------------------
// Networks

/// A ReLU MLP: (weight [out, in], bias [out]) per layer; ReLU after every layer but the last.
struct Mlp {
    layers: Vec<(Var, Var)>,
}

impl Mlp {
    /// PyTorch's `nn.Linear` initialisation: weights and biases U(-1/√fan_in, 1/√fan_in).
    fn new(sizes: &[usize], rng: &mut NpRandom, dev: &Device) -> Result<Self, SacError> {
        let mut layers = Vec::new();
        for s in sizes.windows(2) {
            let (fan_in, out) = (s[0], s[1]);
            let bound = 1.0 / (fan_in as f64).sqrt();
            let mut draw = |n: usize| -> Vec<f32> {
                (0..n).map(|_| rng.uniform(-bound, bound) as f32).collect()
            };
            let w = Tensor::from_vec(draw(out * fan_in), (out, fan_in), dev)?;
            let b = Tensor::from_vec(draw(out), out, dev)?;
            layers.push((Var::from_tensor(&w)?, Var::from_tensor(&b)?));
        }
        Ok(Mlp { layers })
    }

    /// The forward pass; with `grad` false the weights are detached (no graph is kept for them).
    fn forward(&self, x: &Tensor, grad: bool) -> Result<Tensor, SacError> {
        let ts: Vec<(Tensor, Tensor)> = self
            .layers
            .iter()
            .map(|(w, b)| {
                if grad {
                    (w.as_tensor().clone(), b.as_tensor().clone())
                } else {
                    (w.as_tensor().detach(), b.as_tensor().detach())
                }
            })
            .collect();
        mlp_forward(&ts, x)
    }

    fn vars(&self) -> Vec<Var> {
        self.layers
            .iter()
            .flat_map(|(w, b)| [w.clone(), b.clone()])
            .collect()
    }

    fn tensors(&self) -> Vec<(Tensor, Tensor)> {
        self.layers
            .iter()
            .map(|(w, b)| (w.as_tensor().detach(), b.as_tensor().detach()))
            .collect()
    }
}

fn mlp_forward(layers: &[(Tensor, Tensor)], x: &Tensor) -> Result<Tensor, SacError> {
    let mut x = x.clone();
    let last = layers.len() - 1;
    for (i, (w, b)) in layers.iter().enumerate() {
        x = crate::policy::fused::linear(&x, w, b, i < last)?;
    }
    Ok(x)
}

/// The actor: an MLP whose last layer gives `[mean | log_std]` (`2 * act_dim` outputs; SB3's two
/// heads as one matrix).
struct Actor {
    net: Mlp,
    act_dim: usize,
    log_std_min: f64,
    log_std_max: f64,
}

impl Actor {
    /// Mean and clamped log-std of the pre-squash Gaussian, `[N, act_dim]` each.
    fn dist(&self, obs: &Tensor, grad: bool) -> Result<(Tensor, Tensor), SacError> {
        let out = self.net.forward(obs, grad)?;
        let mean = out.narrow(1, 0, self.act_dim)?;
        let log_std = out
            .narrow(1, self.act_dim, self.act_dim)?
            .clamp(self.log_std_min, self.log_std_max)?;
        Ok((mean, log_std))
    }

    /// Reparameterised squashed samples `tanh(mean + σ ε)` and their log-probabilities `[N]`,
    /// for standard normal draws `eps` `[N, act_dim]`.
    fn sample(&self, obs: &Tensor, eps: &Tensor, grad: bool) -> Result<(Tensor, Tensor), SacError> {
        let (mean, log_std) = self.dist(obs, grad)?;
        let u = (mean + (log_std.exp()? * eps)?)?;
        let a = u.tanh()?;
        let logp = squashed_log_prob(&log_std, eps, &a)?;
        Ok((a, logp))
    }
}

/// `log π(a) = Σ_j [log N(u_j; μ_j, σ_j) - log(1 - a_j² + 1e-6)]` with `u = μ + σ ε` and
/// `a = tanh(u)`, per row. `log N(u; μ, σ) = -ε²/2 - log σ - ln(2π)/2`, since `(u - μ)/σ = ε`.
fn squashed_log_prob(log_std: &Tensor, eps: &Tensor, a: &Tensor) -> Result<Tensor, SacError> {
    let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let gauss = (eps.sqr()?.affine(-0.5, -half_ln_2pi)? - log_std)?;
    let correction = a.sqr()?.affine(-1.0, 1.0 + 1e-6)?.log()?;
    Ok((gauss - correction)?.sum(1)?)
}

/// The soft TD target `r + γ (1 - terminated) (min Q' - α log π')`, per row. `terminated` is 1
/// only where the env said so; a truncated transition carries 0 and bootstraps.
fn td_target(
    reward: &Tensor,
    terminated: &Tensor,
    next_q_min: &Tensor,
    next_log_prob: &Tensor,
    alpha: f64,
    gamma: f64,
) -> Result<Tensor, SacError> {
    let soft = (next_q_min - next_log_prob.affine(alpha, 0.0)?)?;
    let not_done = terminated.affine(-1.0, 1.0)?;
    Ok((reward + (not_done * soft)?.affine(gamma, 0.0)?)?)
}

/// `Q(obs, a)` `[N]` of a critic's layers.
fn q_value(layers: &[(Tensor, Tensor)], obs: &Tensor, a: &Tensor) -> Result<Tensor, SacError> {
    let x = Tensor::cat(&[obs, a], 1)?;
    Ok(mlp_forward(layers, &x)?.squeeze(1)?)
}

/// The actor's loss `mean(α log π - min(Q1, Q2)(obs, π))` and its gradients, for samples `pi`
/// and their `logp` taken with the actor's graph, against critics given as detached layers.
/// The critics' forward and backward passes for `∂ min(Q1, Q2) / ∂π` run side by side from a
/// leaf copy of π (ties split in half, as candle's `minimum` does); the actor's own backward
/// pass then takes that gradient as a constant.
fn actor_loss_grads(
    pi: &Tensor,
    logp: &Tensor,
    obs: &Tensor,
    critics: &[Vec<(Tensor, Tensor)>; 2],
    alpha: f64,
    threads: usize,
) -> Result<(Tensor, GradStore), SacError> {
    let n = pi.dim(0)?;
    let pi_leaf = Var::from_tensor(&pi.detach())?;
    let q = |k: usize| q_value(&critics[k], obs, pi_leaf.as_tensor());
    let (qp1, qp2) = side_by_side(threads, || q(0), || q(1));
    let (qp1, qp2) = (qp1?, qp2?);
    let (d1, d2) = (qp1.detach(), qp2.detach());
    let qmin = d1.minimum(&d2)?;
    let (m1, m2) = (
        qmin.eq(&d1)?.to_dtype(DType::F32)?,
        qmin.eq(&d2)?.to_dtype(DType::F32)?,
    );
    // ∂(-mean min(Q1, Q2)) / ∂Q_i.
    let g = -1.0 / n as f64;
    let c1 = (m1.affine(g, 0.0)? / m2.affine(1.0, 1.0)?)?;
    let c2 = (m2.affine(g, 0.0)? / m1.affine(1.0, 1.0)?)?;
    let dpi = |qp: &Tensor, c: &Tensor| -> Result<Tensor, SacError> {
        let grads = (qp * c)?.sum_all()?.backward()?;
        match grads.get(pi_leaf.as_tensor()) {
            Some(g) => Ok(g.clone()),
            None => Ok(pi_leaf.as_tensor().zeros_like()?),
        }
    };
    let (dpi1, dpi2) = side_by_side(threads, || dpi(&qp1, &c1), || dpi(&qp2, &c2));
    let dpi = (dpi1? + dpi2?)?.detach();
    let entropy_term = logp.affine(alpha, 0.0)?.mean_all()?;
    let surrogate = (&entropy_term + (pi * &dpi)?.sum_all()?)?;
    let loss = (entropy_term.detach() - qmin.mean_all()?)?;
    Ok((loss, surrogate.backward()?))
}

/// `(a(), b())`, on two threads when `threads` is 2 or more (the calling thread runs `a`), else
/// one after the other. Each closure's work is the same either way, so the results are too.
fn side_by_side<A: Send, B: Send>(
    threads: usize,
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    if threads < 2 {
        return (a(), b());
    }
    std::thread::scope(|s| {
        let hb = s.spawn(b);
        let ra = a();
        (
            ra,
            hb.join().unwrap_or_else(|e| std::panic::resume_unwind(e)),
        )
    })
}

// ---------------------------------------------------------------------------------------------
// Adam

/// PyTorch's Adam (β 0.9, 0.999, ε 1e-8, no weight decay), with its moments as plain vectors:
/// `m = β1 m + (1-β1) g`, `v = β2 v + (1-β2) g²`, `p -= lr/(1-β1^t) · m / (√v/√(1-β2^t) + ε)`.
struct Adam {
    lr: f64,
    t: u64,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
}

impl Adam {
    const B1: f32 = 0.9;
    const B2: f32 = 0.999;
    const EPS: f32 = 1e-8;

    fn new(sizes: &[usize], lr: f64) -> Self {
        Adam {
            lr,
            t: 0,
            m: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            v: sizes.iter().map(|&n| vec![0.0; n]).collect(),
        }
    }

    /// One step over parameter slices `params[i]` with gradients `grads[i]`.
    fn step_slices(&mut self, params: &mut [&mut [f32]], grads: &[&[f32]]) {
        self.t += 1;
        let bc1 = 1.0 - (Self::B1 as f64).powi(self.t as i32);
        let bc2 = 1.0 - (Self::B2 as f64).powi(self.t as i32);
        let step_size = (self.lr / bc1) as f32;
        let bc2_sqrt = bc2.sqrt() as f32;
        for (k, (p, g)) in params.iter_mut().zip(grads).enumerate() {
            // Zipped slices (no bounds checks), so the loop vectorises; the same f32 operations
            // in the same order for every element either way.
            let (m, v) = (&mut self.m[k], &mut self.v[k]);
            for (((p, g), m), v) in p
                .iter_mut()
                .zip(g.iter())
                .zip(m.iter_mut())
                .zip(v.iter_mut())
            {
                *m = Self::B1 * *m + (1.0 - Self::B1) * g;
                *v = Self::B2 * *v + (1.0 - Self::B2) * g * g;
                let denom = v.sqrt() / bc2_sqrt + Self::EPS;
                *p -= step_size * *m / denom;
            }
        }
    }

    /// One step on `vars` with the gradients in `grads` (a missing gradient counts as zero).
    fn step(&mut self, vars: &[Var], grads: &GradStore) -> Result<(), SacError> {
        let mut ps: Vec<Vec<f32>> = Vec::with_capacity(vars.len());
        let mut gs: Vec<Vec<f32>> = Vec::with_capacity(vars.len());
        for v in vars {
            let p: Vec<f32> = v.as_tensor().flatten_all()?.to_vec1()?;
            let g: Vec<f32> = match grads.get(v.as_tensor()) {
                Some(g) => g.flatten_all()?.to_vec1()?,
                None => vec![0.0; p.len()],
            };
            ps.push(p);
            gs.push(g);
        }
        {
            let mut pm: Vec<&mut [f32]> = ps.iter_mut().map(|p| p.as_mut_slice()).collect();
            let gr: Vec<&[f32]> = gs.iter().map(|g| g.as_slice()).collect();
            self.step_slices(&mut pm, &gr);
        }
        for (v, p) in vars.iter().zip(ps) {
            v.set(&Tensor::from_vec(
                p,
                v.as_tensor().shape(),
                v.as_tensor().device(),
            )?)?;
        }
        Ok(())
    }

    fn save(&self, name: &str, out: &mut HashMap<String, Tensor>) -> Result<(), SacError> {
        for (k, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            out.insert(
                format!("adam.{name}.{k}.m"),
                Tensor::from_slice(m, m.len(), &Device::Cpu)?,
            );
            out.insert(
                format!("adam.{name}.{k}.v"),
                Tensor::from_slice(v, v.len(), &Device::Cpu)?,
            );
        }
        Ok(())
    }

    fn load(
        &mut self,
        name: &str,
        t: u64,
        tensors: &mut HashMap<String, Tensor>,
    ) -> Result<(), String> {
        self.t = t;
        for k in 0..self.m.len() {
            for (which, dst) in [("m", &mut self.m[k]), ("v", &mut self.v[k])] {
                let key = format!("adam.{name}.{k}.{which}");
                let x = tensors.remove(&key).ok_or(format!("no tensor {key}"))?;
                let x: Vec<f32> = x.to_vec1().map_err(|e| format!("{key}: {e}"))?;
                if x.len() != dst.len() {
                    return Err(format!(
                        "{key} has {} entries, expected {}",
                        x.len(),
                        dst.len()
                    ));
                }
                *dst = x;
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Replay buffer

/// A ring buffer of transitions, f32 throughout.
struct Replay {
    cap: usize,
    obs_dim: usize,
    act_dim: usize,
    /// Next slot to write.
    pos: usize,
    len: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    /// Actions in [-1, 1] (before scaling to the env's bounds).
    act: Vec<f32>,
    rew: Vec<f32>,
    /// 1 for a true termination, 0 otherwise (a truncation included).
    term: Vec<f32>,
}

impl Replay {
    fn new(cap: usize, obs_dim: usize, act_dim: usize) -> Self {
        Replay {
            cap,
            obs_dim,
            act_dim,
            pos: 0,
            len: 0,
            obs: vec![0.0; cap * obs_dim],
            next_obs: vec![0.0; cap * obs_dim],
            act: vec![0.0; cap * act_dim],
            rew: vec![0.0; cap],
            term: vec![0.0; cap],
        }
    }

    fn add(&mut self, obs: &[f64], act: &[f32], rew: f64, terminated: bool, next_obs: &[f64]) {
        self.put(self.pos, obs, act, rew, terminated, next_obs);
        self.pos = (self.pos + 1) % self.cap;
        self.len = (self.len + 1).min(self.cap);
    }

    /// Writes slot `i` (the counters are the caller's).
    fn put(
        &mut self,
        i: usize,
        obs: &[f64],
        act: &[f32],
        rew: f64,
        terminated: bool,
        next_obs: &[f64],
    ) {
        let (o, a) = (self.obs_dim, self.act_dim);
        for (d, s) in self.obs[i * o..(i + 1) * o].iter_mut().zip(obs) {
            *d = *s as f32;
        }
        for (d, s) in self.next_obs[i * o..(i + 1) * o].iter_mut().zip(next_obs) {
            *d = *s as f32;
        }
        self.act[i * a..(i + 1) * a].copy_from_slice(act);
        self.rew[i] = rew as f32;
        self.term[i] = if terminated { 1.0 } else { 0.0 };
    }

    /// The slot of the `k`-th oldest transition.
    fn slot(&self, k: usize) -> usize {
        if self.len < self.cap {
            k
        } else {
            (self.pos + k) % self.cap
        }
    }

    /// Slot `i` folded into an FNV-1a hash, bit by bit as stored.
    fn hash_slot(&self, i: usize, mut h: u64) -> u64 {
        let (o, a) = (self.obs_dim, self.act_dim);
        let words = self.obs[i * o..(i + 1) * o]
            .iter()
            .chain(&self.act[i * a..(i + 1) * a])
            .chain([&self.rew[i], &self.term[i]])
            .chain(&self.next_obs[i * o..(i + 1) * o]);
        for x in words {
            for b in x.to_bits().to_le_bytes() {
                h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
            }
        }
        h
    }

    /// `(obs, act, rew, term, next_obs)` of slots `idx`, as tensors.
    fn gather(&self, idx: &[usize], dev: &Device) -> Result<[Tensor; 5], SacError> {
        let (n, o, a) = (idx.len(), self.obs_dim, self.act_dim);
        let rows = |src: &[f32], w: usize| -> Vec<f32> {
            let mut v = Vec::with_capacity(n * w);
            for &i in idx {
                v.extend_from_slice(&src[i * w..(i + 1) * w]);
            }
            v
        };
        Ok([
            Tensor::from_vec(rows(&self.obs, o), (n, o), dev)?,
            Tensor::from_vec(rows(&self.act, a), (n, a), dev)?,
            Tensor::from_vec(rows(&self.rew, 1), n, dev)?,
            Tensor::from_vec(rows(&self.term, 1), n, dev)?,
            Tensor::from_vec(rows(&self.next_obs, o), (n, o), dev)?,
        ])
    }

    /// The filled part of every array, in slot order.
    fn parts(&self) -> [(&[f32], usize); 5] {
        let (n, o, a) = (self.len, self.obs_dim, self.act_dim);
        [
            (&self.obs[..n * o], n * o),
            (&self.next_obs[..n * o], n * o),
            (&self.act[..n * a], n * a),
            (&self.rew[..n], n),
            (&self.term[..n], n),
        ]
    }

    fn write(&self, path: &Path) -> Result<(), SacError> {
        let f = std::fs::File::create(path).map_err(io_err(path))?;
        let mut w = BufWriter::with_capacity(1 << 20, f);
        let mut bytes = Vec::with_capacity(1 << 18);
        for (part, _) in self.parts() {
            for chunk in part.chunks(1 << 16) {
                bytes.clear();
                for x in chunk {
                    bytes.extend_from_slice(&x.to_le_bytes());
                }
                w.write_all(&bytes).map_err(io_err(path))?;
            }
        }
        let f = w.into_inner().map_err(|e| io_err(path)(e.into_error()))?;
        f.sync_all().map_err(io_err(path))
    }

    fn read(&mut self, path: &Path, pos: usize, len: usize) -> Result<(), String> {
        if len > self.cap || pos >= self.cap.max(1) || (len < self.cap && pos != len) {
            return Err(format!(
                "buffer position {pos} / length {len} do not fit capacity {}",
                self.cap
            ));
        }
        let f = std::fs::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let want = (len * (2 * self.obs_dim + self.act_dim + 2) * 4) as u64;
        let got = f.metadata().map_err(|e| e.to_string())?.len();
        if got != want {
            return Err(format!("buffer.bin has {got} bytes, expected {want}"));
        }
        let mut r = BufReader::with_capacity(1 << 20, f);
        self.len = len;
        self.pos = pos;
        let (o, a) = (self.obs_dim, self.act_dim);
        let mut bytes = vec![0u8; 1 << 18];
        for (dst, n) in [
            (&mut self.obs, len * o),
            (&mut self.next_obs, len * o),
            (&mut self.act, len * a),
            (&mut self.rew, len),
            (&mut self.term, len),
        ] {
            for chunk in dst[..n].chunks_mut(1 << 16) {
                let b = &mut bytes[..chunk.len() * 4];
                r.read_exact(b).map_err(|e| format!("buffer.bin: {e}"))?;
                for (x, q) in chunk.iter_mut().zip(b.chunks_exact(4)) {
                    *x = f32::from_le_bytes([q[0], q[1], q[2], q[3]]);
                }
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// The trainer and its resume state

/// The episode in progress: enough to rebuild the env exactly (reset seed, the actions given).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct Episode {
    seed: u64,
    ret: f64,
    len: usize,
    /// The actions as passed to `Env::step` (scaled to the bounds), `len * act_dim`.
    actions: Vec<f32>,
}

/// Sums over the log interval in progress.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct Interval {
    episodes: usize,
    ret: f64,
    len: usize,
    updates: usize,
    q_loss: f64,
    actor_loss: f64,
    alpha: f64,
    entropy: f64,
    q: f64,
}

/// `state.json` of the resume state.
#[derive(serde::Serialize, serde::Deserialize)]
struct State {
    format: u32,
    spec: EnvSpec,
    config: SacConfig,
    steps: usize,
    updates: usize,
    episodes: usize,
    next_episode: u64,
    episode: Episode,
    interval: Interval,
    rng: [u64; 4],
    log_alpha: f32,
    adam_t: [u64; 3],
    buffer_pos: usize,
    buffer_len: usize,
    /// Gradient steps wait until this step: a run resumed from a carried state refills its
    /// replay buffer first (0 for a run that never lost its buffer).
    #[serde(default)]
    refill_until: usize,
    seconds: f64,
    history: Vec<SacLog>,
}

const FORMAT: u32 = 1;

struct Sac {
    c: SacConfig,
    spec: EnvSpec,
    env: Box<dyn Env>,
    dev: Device,
    obs_dim: usize,
    act_dim: usize,
    mid: Vec<f32>,
    half: Vec<f32>,
    bounds: TanhBounds,
    actor: Actor,
    q: [Mlp; 2],
    q_target: [Vec<(Tensor, Tensor)>; 2],
    actor_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
    log_alpha: f32,
    target_entropy: f64,
    buf: Replay,
    rng: NpRandom,
    steps: usize,
    updates: usize,
    episodes: usize,
    next_episode: u64,
    obs: Vec<f64>,
    episode: Episode,
    interval: Interval,
    history: Vec<SacLog>,
    /// The record of an unfinished interval shown at the end of a sitting (not in the state).
    tail: Option<SacLog>,
    seconds_before: f64,
    /// See [`State::refill_until`].
    refill_until: usize,
    /// What a resume from a carried state rebuilt (`None` otherwise).
    rebuilt: Option<Rebuilt>,
}

fn sizes(vars: &[Var]) -> Vec<usize> {
    vars.iter().map(|v| v.as_tensor().elem_count()).collect()
}

impl Sac {
    fn new(spec: EnvSpec, c: &SacConfig) -> Result<Self, SacError> {
        if c.batch == 0 || c.buffer_size == 0 || c.utd == 0 || c.hidden.is_empty() {
            return Err(SacError::Setting(
                "batch, buffer size, utd and hidden layers must be at least 1".into(),
            ));
        }
        if c.buffer_size < c.batch {
            return Err(SacError::Setting(format!(
                "buffer size {} is below the batch {}",
                c.buffer_size, c.batch
            )));
        }
        if !(c.lr > 0.0 && c.lr.is_finite() && c.alpha_init > 0.0) {
            return Err(SacError::Setting(
                "lr and alpha_init must be positive".into(),
            ));
        }
        if c.learning_starts < c.batch {
            return Err(SacError::Setting(format!(
                "learning_starts {} is below the batch {}",
                c.learning_starts, c.batch
            )));
        }
        let dev = Device::Cpu;
        let env = spec.build()?;
        let obs_dim = env.obs_dim();
        let (low, high) = match env.action_space() {
            ActionSpace::Box { low, high } => (low, high),
            ActionSpace::Discrete(_) => {
                return Err(SacError::Setting(format!(
                    "{} has a discrete action space; SAC needs a Box space",
                    spec.id
                )));
            }
        };
        let act_dim = low.len();
        let bounds = TanhBounds { low, high };
        let (mid, half) = bounds.mid_half();
        let mut rng = NpRandom::from_seed(c.seed);
        let with = |first: usize, last: usize| {
            let mut s = vec![first];
            s.extend_from_slice(&c.hidden);
            s.push(last);
            s
        };
        let actor = Actor {
            net: Mlp::new(&with(obs_dim, 2 * act_dim), &mut rng, &dev)?,
            act_dim,
            log_std_min: c.log_std_min,
            log_std_max: c.log_std_max,
        };
        let q = [
            Mlp::new(&with(obs_dim + act_dim, 1), &mut rng, &dev)?,
            Mlp::new(&with(obs_dim + act_dim, 1), &mut rng, &dev)?,
        ];
        let q_target = [q[0].tensors(), q[1].tensors()];
        let critic_vars: Vec<Var> = q.iter().flat_map(|m| m.vars()).collect();
        let actor_opt = Adam::new(&sizes(&actor.net.vars()), c.lr);
        let critic_opt = Adam::new(&sizes(&critic_vars), c.lr);
        let alpha_opt = Adam::new(&[1], c.lr);
        let target_entropy = c.target_entropy.unwrap_or(-(act_dim as f64));
        let buf = Replay::new(c.buffer_size, obs_dim, act_dim);
        let mut s = Sac {
            c: c.clone(),
            spec,
            env,
            dev,
            obs_dim,
            act_dim,
            mid,
            half,
            bounds,
            actor,
            q,
            q_target,
            actor_opt,
            critic_opt,
            alpha_opt,
            log_alpha: (c.alpha_init as f32).ln(),
            target_entropy,
            buf,
            rng,
            steps: 0,
            updates: 0,
            episodes: 0,
            next_episode: 0,
            obs: Vec::new(),
            episode: Episode::default(),
            interval: Interval::default(),
            history: Vec::new(),
            tail: None,
            seconds_before: 0.0,
            refill_until: 0,
            rebuilt: None,
        };
        s.start_episode();
        Ok(s)
    }

    /// The reset seed of the run's `index`-th episode.
    fn episode_seed(&self, index: u64) -> u64 {
        self.c.seed.wrapping_mul(1 << 32).wrapping_add(index)
    }

    fn start_episode(&mut self) {
        let seed = self.episode_seed(self.next_episode);
        self.next_episode += 1;
        self.obs = self.env.reset(seed);
        self.episode = Episode {
            seed,
            ..Episode::default()
        };
    }

    fn normals(&mut self, n: usize) -> Vec<f32> {
        (0..n)
            .map(|_| crate::policy::standard_normal(&mut self.rng) as f32)
            .collect()
    }

    /// One env step: a random action before `learning_starts`, else a sample of the actor.
    fn env_step(&mut self) -> Result<(), SacError> {
        let a: Vec<f32> = if self.steps < self.c.learning_starts {
            (0..self.act_dim)
                .map(|_| self.rng.uniform(-1.0, 1.0) as f32)
                .collect()
        } else {
            let o: Vec<f32> = self.obs.iter().map(|&x| x as f32).collect();
            let o = Tensor::from_vec(o, (1, self.obs_dim), &self.dev)?;
            let eps = self.normals(self.act_dim);
            let eps = Tensor::from_vec(eps, (1, self.act_dim), &self.dev)?;
            let (a, _) = self.actor.sample(&o, &eps, false)?;
            a.flatten_all()?.to_vec1()?
        };
        let env_a = scale(&a, (&self.mid, &self.half));
        let step = self.env.step(Action::Box(&env_a))?;
        self.buf
            .add(&self.obs, &a, step.reward, step.terminated, &step.obs);
        self.episode.ret += step.reward;
        self.episode.len += 1;
        self.episode.actions.extend_from_slice(&env_a);
        self.steps += 1;
        if step.terminated || step.truncated {
            self.episodes += 1;
            self.interval.episodes += 1;
            self.interval.ret += self.episode.ret;
            self.interval.len += self.episode.len;
            self.start_episode();
        } else {
            self.obs = step.obs;
        }
        Ok(())
    }

    /// One gradient step: α, the critics, the actor (against the updated critics), the targets.
    fn update(&mut self) -> Result<(), SacError> {
        let n = self.c.batch;
        let idx: Vec<usize> = (0..n)
            .map(|_| (self.rng.next_u64() % self.buf.len as u64) as usize)
            .collect();
        let [obs, act, rew, term, next_obs] = self.buf.gather(&idx, &self.dev)?;
        let eps = self.normals(n * self.act_dim);
        let eps = Tensor::from_vec(eps, (n, self.act_dim), &self.dev)?;
        let eps_next = self.normals(n * self.act_dim);
        let eps_next = Tensor::from_vec(eps_next, (n, self.act_dim), &self.dev)?;

        // The actor's samples for this batch (with its graph, for the actor's loss) and for the
        // next observations (for the TD target), side by side.
        let actor = &self.actor;
        let (now, next) = side_by_side(
            self.c.threads,
            || actor.sample(&obs, &eps, true),
            || actor.sample(&next_obs, &eps_next, false),
        );
        let ((pi, logp), (next_a, next_logp)) = (now?, next?);

        // The entropy coefficient of this step, then its own update.
        let alpha = self.log_alpha.exp() as f64;
        let logp_v: Vec<f32> = logp.to_vec1()?;
        let mean_logp = logp_v.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        if self.c.autotune {
            // d/d log α of -mean(log α (log π + target)) = -mean(log π + target).
            let g = -(mean_logp + self.target_entropy) as f32;
            let mut p = [self.log_alpha];
            self.alpha_opt.step_slices(&mut [&mut p[..]], &[&[g][..]]);
            self.log_alpha = p[0];
        }

        // Critics. Each critic's target forward, and then its loss and backward pass, run on a
        // thread of their own (`side_by_side`): they share nothing but the detached TD target,
        // and the gradients are those of the summed loss.
        let (t1, t2) = (&self.q_target[0], &self.q_target[1]);
        let (q1t, q2t) = side_by_side(
            self.c.threads,
            || q_value(t1, &next_obs, &next_a),
            || q_value(t2, &next_obs, &next_a),
        );
        let y = td_target(
            &rew,
            &term,
            &q1t?.minimum(&q2t?)?,
            &next_logp,
            alpha,
            self.c.gamma,
        )?;
        let critic = |q: &Mlp| -> Result<(Tensor, Tensor, GradStore), SacError> {
            let qv = q_value(&q.tensors_tracked(), &obs, &act)?;
            let loss = (&qv - &y)?.sqr()?.mean_all()?.affine(0.5, 0.0)?;
            let grads = loss.backward()?;
            Ok((qv, loss, grads))
        };
        let (c1, c2) = side_by_side(self.c.threads, || critic(&self.q[0]), || critic(&self.q[1]));
        let ((q1, l1, mut grads), (q2, l2, mut g2)) = (c1?, c2?);
        for v in self.q[1].vars() {
            if let Some(g) = g2.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), g);
            }
        }
        let q_loss = (l1 + l2)?;
        let critic_vars: Vec<Var> = self.q.iter().flat_map(|m| m.vars()).collect();
        self.critic_opt.step(&critic_vars, &grads)?;

        // Actor, against the updated critics (their weights detached).
        let critics = [self.q[0].tensors(), self.q[1].tensors()];
        let (actor_loss, grads) =
            actor_loss_grads(&pi, &logp, &obs, &critics, alpha, self.c.threads)?;
        let actor_vars = self.actor.net.vars();
        self.actor_opt.step(&actor_vars, &grads)?;

        // Polyak averaging of the targets.
        let tau = self.c.tau;
        for (t, q) in self.q_target.iter_mut().zip(&self.q) {
            for ((tw, tb), (w, b)) in t.iter_mut().zip(&q.layers) {
                // Detached: a target must not carry a graph back through its history.
                *tw = (tw.affine(1.0 - tau, 0.0)? + w.as_tensor().detach().affine(tau, 0.0)?)?;
                *tb = (tb.affine(1.0 - tau, 0.0)? + b.as_tensor().detach().affine(tau, 0.0)?)?;
            }
        }

        self.updates += 1;
        let iv = &mut self.interval;
        iv.updates += 1;
        iv.q_loss += q_loss.to_scalar::<f32>()? as f64;
        iv.actor_loss += actor_loss.to_scalar::<f32>()? as f64;
        iv.alpha += alpha;
        iv.entropy -= mean_logp;
        iv.q += ((q1.mean_all()? + q2.mean_all()?)?.to_scalar::<f32>()? as f64) * 0.5;
        Ok(())
    }

    /// The log interval so far as a record (the interval goes on).
    fn peek_log(&self, steps_per_second: f64) -> SacLog {
        let iv = &self.interval;
        let per_ep = |x: f64| (iv.episodes > 0).then(|| x / iv.episodes as f64);
        let per_up = |x: f64| (iv.updates > 0).then(|| x / iv.updates as f64);
        SacLog {
            steps: self.steps,
            updates: self.updates,
            episodes: self.episodes,
            mean_episode_return: per_ep(iv.ret),
            mean_episode_length: per_ep(iv.len as f64),
            interval_episodes: iv.episodes,
            q_loss: per_up(iv.q_loss),
            actor_loss: per_up(iv.actor_loss),
            alpha: per_up(iv.alpha),
            entropy: per_up(iv.entropy),
            mean_q: per_up(iv.q),
            steps_per_second,
        }
    }

    /// Closes the log interval: its record, added to the history.
    fn log(&mut self, steps_per_second: f64) -> SacLog {
        let l = self.peek_log(steps_per_second);
        self.interval = Interval::default();
        self.tail = None;
        self.history.push(l.clone());
        l
    }

    /// The history with the unfinished interval's record at the end, if any (what
    /// `metrics.json` holds; a resumed run closes that interval where an uninterrupted one would).
    fn metrics(&self) -> Vec<SacLog> {
        let mut h = self.history.clone();
        h.extend(self.tail.clone());
        h
    }

    /// The deterministic actor as a policy checkpoint: the trunk and the mean head, the mean
    /// squashed into the bounds (`tanh_mean`). Its log-std (used only when sampling, e.g. for
    /// preference pairs) is the actor's mean log-std over the last (up to) 1000 stored states
    /// plus `ln half`: the pre-squash spread in action units, an approximation of a
    /// state-dependent spread by a fixed one.
    fn policy(&self) -> Result<GaussianMlp, SacError> {
        let l = &self.actor.net.layers;
        let mut layers: Vec<(Var, Var)> = Vec::new();
        for (w, b) in &l[..l.len() - 1] {
            layers.push((
                Var::from_tensor(&w.as_tensor().copy()?)?,
                Var::from_tensor(&b.as_tensor().copy()?)?,
            ));
        }
        let (w, b) = &l[l.len() - 1];
        layers.push((
            Var::from_tensor(&w.as_tensor().narrow(0, 0, self.act_dim)?.copy()?)?,
            Var::from_tensor(&b.as_tensor().narrow(0, 0, self.act_dim)?.copy()?)?,
        ));
        let mut log_std = vec![-1.0f32; self.act_dim];
        let n = self.buf.len.min(1000);
        if n > 0 {
            let idx: Vec<usize> = (0..n)
                .map(|k| (self.buf.pos + self.buf.cap - 1 - k) % self.buf.cap)
                .collect();
            let [obs, ..] = self.buf.gather(&idx, &self.dev)?;
            let (_, ls) = self.actor.dist(&obs, false)?;
            let ls: Vec<f32> = ls.mean(0)?.to_vec1()?;
            for (d, (s, h)) in log_std.iter_mut().zip(ls.iter().zip(&self.half)) {
                *d = s + h.ln();
            }
        }
        let log_std = Var::from_tensor(&Tensor::from_vec(log_std, self.act_dim, &self.dev)?)?;
        let config = PolicyConfig {
            format_version: None,
            arch: "gaussian_mlp".into(),
            env_id: self.spec.id,
            obs_layout: self.spec.humanoid_obs,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            hidden: self.c.hidden.clone(),
            activation: Activation::Relu,
            obs_norm: None,
            tanh_mean: Some(self.bounds.clone()),
            provenance: serde_json::json!({
                "trained_by": "pairlab train sac",
                "sac": self.c,
                "steps": self.steps,
            }),
        };
        Ok(GaussianMlp::from_parts(config, layers, log_std)?)
    }

    fn named_tensors(&self) -> Result<HashMap<String, Tensor>, SacError> {
        let mut t = HashMap::new();
        let mut put = |name: String, layers: &[(Tensor, Tensor)]| {
            for (i, (w, b)) in layers.iter().enumerate() {
                t.insert(format!("{name}.{i}.weight"), w.clone());
                t.insert(format!("{name}.{i}.bias"), b.clone());
            }
        };
        put("actor".into(), &self.actor.net.tensors());
        for k in 0..2 {
            put(format!("q{k}"), &self.q[k].tensors());
            put(format!("q{k}_target"), &self.q_target[k]);
        }
        self.actor_opt.save("actor", &mut t)?;
        self.critic_opt.save("critic", &mut t)?;
        self.alpha_opt.save("alpha", &mut t)?;
        t.insert(
            "log_alpha".into(),
            Tensor::from_vec(vec![self.log_alpha], 1, &self.dev)?,
        );
        Ok(t)
    }

    /// Writes `<out>/resume/` atomically: into `resume.tmp/`, synced, then renamed over it.
    fn save_resume(&self, out: &Path, seconds: f64) -> Result<(), SacError> {
        let tmp = out.join("resume.tmp");
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
        let nets = tmp.join("nets.safetensors");
        candle_core::safetensors::save(&self.named_tensors()?, &nets)?;
        self.buf.write(&tmp.join("buffer.bin"))?;
        let state = State {
            format: FORMAT,
            spec: self.spec,
            config: self.c.clone(),
            steps: self.steps,
            updates: self.updates,
            episodes: self.episodes,
            next_episode: self.next_episode,
            episode: self.episode.clone(),
            interval: self.interval.clone(),
            rng: self.rng.to_words(),
            log_alpha: self.log_alpha,
            adam_t: [self.actor_opt.t, self.critic_opt.t, self.alpha_opt.t],
            buffer_pos: self.buf.pos,
            buffer_len: self.buf.len,
            refill_until: self.refill_until,
            seconds,
            history: self.history.clone(),
        };
        let path = tmp.join("state.json");
        let f = std::fs::File::create(&path).map_err(io_err(&path))?;
        let mut w = BufWriter::new(f);
        serde_json::to_writer(&mut w, &state).expect("state serialises");
        let f = w.into_inner().map_err(|e| io_err(&path)(e.into_error()))?;
        f.sync_all().map_err(io_err(&path))?;
        std::fs::File::open(&nets)
            .and_then(|f| f.sync_all())
            .map_err(io_err(&nets))?;
        let (dst, old) = (out.join("resume"), out.join("resume.old"));
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
        }
        if dst.exists() {
            std::fs::rename(&dst, &old).map_err(io_err(&dst))?;
        }
        std::fs::rename(&tmp, &dst).map_err(io_err(&dst))?;
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
        }
        Ok(())
    }

    /// Rebuilds a run from a resume state written by [`Sac::save_resume`] under `c` (which may
    /// change only the step count, the checkpoint and the log cadence).
    fn load(dir: &Path, spec: EnvSpec, c: &SacConfig) -> Result<Self, SacError> {
        let bad = |problem: String| SacError::Resume {
            path: dir.to_path_buf(),
            problem,
        };
        let st = read_state(dir)?;
        if st.spec != spec {
            return Err(bad(format!(
                "the run is on {:?}, asked for {:?}",
                st.spec, spec
            )));
        }
        let (was, now) = (
            serde_json::to_value(st.config.what_matters()).expect("config serialises"),
            serde_json::to_value(c.what_matters()).expect("config serialises"),
        );
        if was != now {
            let diff: Vec<String> = was
                .as_object()
                .expect("an object")
                .iter()
                .filter(|(k, v)| now.get(k.as_str()) != Some(v))
                .map(|(k, v)| format!("{k}: was {v}, now {}", now[k.as_str()]))
                .collect();
            return Err(bad(format!(
                "the settings differ ({}); only --steps, --checkpoint-every and --log-every may change",
                diff.join("; ")
            )));
        }
        if st.steps > c.total_steps {
            return Err(bad(format!(
                "the run is at step {}, past --steps {}",
                st.steps, c.total_steps
            )));
        }
        let mut s = Sac::new(spec, c)?;
        let mut t = candle_core::safetensors::load(dir.join("nets.safetensors"), &Device::Cpu)
            .map_err(|e| bad(format!("nets.safetensors: {e}")))?;
        let mut take = |name: String, like: &Tensor| -> Result<Tensor, SacError> {
            let x = t
                .remove(&name)
                .ok_or_else(|| bad(format!("no tensor {name}")))?;
            if x.dims() != like.dims() || x.dtype() != DType::F32 {
                return Err(bad(format!(
                    "{name} is {:?}, expected {:?}",
                    x.dims(),
                    like.dims()
                )));
            }
            Ok(x)
        };
        for (i, (w, b)) in s.actor.net.layers.iter().enumerate() {
            w.set(&take(format!("actor.{i}.weight"), w.as_tensor())?)?;
            b.set(&take(format!("actor.{i}.bias"), b.as_tensor())?)?;
        }
        for k in 0..2 {
            for (i, (w, b)) in s.q[k].layers.iter().enumerate() {
                w.set(&take(format!("q{k}.{i}.weight"), w.as_tensor())?)?;
                b.set(&take(format!("q{k}.{i}.bias"), b.as_tensor())?)?;
            }
            for (i, (w, b)) in s.q_target[k].iter_mut().enumerate() {
                *w = take(format!("q{k}_target.{i}.weight"), w)?;
                *b = take(format!("q{k}_target.{i}.bias"), b)?;
            }
        }
        let la = take(
            "log_alpha".into(),
            &Tensor::zeros(1, DType::F32, &Device::Cpu)?,
        )?;
        s.actor_opt
            .load("actor", st.adam_t[0], &mut t)
            .map_err(bad)?;
        s.critic_opt
            .load("critic", st.adam_t[1], &mut t)
            .map_err(bad)?;
        s.alpha_opt
            .load("alpha", st.adam_t[2], &mut t)
            .map_err(bad)?;
        s.log_alpha = la.to_vec1::<f32>()?[0];
        let buffer = dir.join("buffer.bin");
        let mut carried = !buffer.exists();
        if !carried {
            s.buf
                .read(&buffer, st.buffer_pos, st.buffer_len)
                .map_err(bad)?;
            s.refill_until = st.refill_until;
        } else if dir.join(CARRIED).exists() {
            // Carried with its buffer as actions: the buffer is rebuilt by replaying them.
            let r = s.rebuild(dir, &st).map_err(|e| match e {
                SacError::Setting(p) => bad(p),
                e => e,
            })?;
            s.refill_until = st.refill_until;
            // Where every episode replayed as it was, the episode in progress is replayed
            // too (below) and the run goes on bit for bit; elsewhere a new one starts.
            carried = r.identical < r.episodes;
            s.rebuilt = Some(r);
        } else {
            // A carried state: the networks, the optimizers and the counters without the
            // transitions. The buffer starts empty and the current policy refills it.
            if c.refill < c.batch {
                return Err(bad(format!(
                    "there is no buffer.bin (a carried state), and --refill {} is below the \
                     batch {}: the buffer needs at least a batch before a gradient step",
                    c.refill, c.batch
                )));
            }
            s.refill_until = st.steps + c.refill;
        }
        s.rng = NpRandom::from_words(st.rng);
        s.steps = st.steps;
        s.updates = st.updates;
        s.episodes = st.episodes;
        s.next_episode = st.next_episode;
        s.interval = st.interval;
        s.history = st.history;
        s.seconds_before = st.seconds;
        if carried {
            // A carried state may be resumed on another machine, whose MuJoCo and gemm need not
            // round as the first one did; a warm restart does not need the episode in progress
            // back, so a new one starts (its steps stay counted, its return is not recorded).
            s.start_episode();
            return Ok(s);
        }
        // The episode in progress, replayed from its seed: the same MuJoCo data as before.
        let ep = st.episode;
        if ep.actions.len() != ep.len * s.act_dim {
            return Err(bad("the episode's actions do not fit its length".into()));
        }
        s.obs = s.env.reset(ep.seed);
        let mut ret = 0.0;
        for a in ep.actions.chunks(s.act_dim) {
            let step = s.env.step(Action::Box(a))?;
            if step.terminated || step.truncated {
                return Err(bad("the episode in progress ended during its replay".into()));
            }
            ret += step.reward;
            s.obs = step.obs;
        }
        if ret.to_bits() != ep.ret.to_bits() {
            return Err(bad(format!(
                "the replayed episode returned {ret}, the state says {}",
                ep.ret
            )));
        }
        s.episode = ep;
        Ok(s)
    }
}

impl Mlp {
    fn tensors_tracked(&self) -> Vec<(Tensor, Tensor)> {
        self.layers
            .iter()
            .map(|(w, b)| (w.as_tensor().clone(), b.as_tensor().clone()))
            .collect()
    }
}

/// Keeps the policy of a periodic checkpoint as `out/snapshots/STEPS/` (an ordinary policy
/// checkpoint, a few hundred KB), so that a later evaluation can pick the best of the run and not
/// only its last; written to a temporary directory first and renamed, so a snapshot is whole.
fn snapshot(s: &Sac, out: &Path) -> Result<(), SacError> {
    let dir = out.join("snapshots");
    let (tmp, dst) = (
        dir.join(format!(".tmp-{}", s.steps)),
        dir.join(format!("{:08}", s.steps)),
    );
    for d in [&tmp, &dst] {
        if d.exists() {
            std::fs::remove_dir_all(d).map_err(io_err(d))?;
        }
    }
    std::fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    s.policy()?.save(&tmp)?;
    std::fs::rename(&tmp, &dst).map_err(io_err(&dst))?;
    Ok(())
}

/// Where `out`'s resume state is, if it has one (`resume/`, or `resume.old/` when a save was cut
/// between its two renames).
pub fn resume_dir(out: &Path) -> Option<PathBuf> {
    ["resume", "resume.old"]
        .iter()
        .map(|d| out.join(d))
        .find(|d| d.join("state.json").is_file())
}

// ---------------------------------------------------------------------------------------------
// Carrying a run to another machine

/// `replay.json` of a carried state ([`carry`]): the replay buffer as the actions that rebuild it.
const CARRIED: &str = "replay.json";

/// FNV-1a's offset basis.
const FNV: u64 = 0xcbf2_9ce4_8422_2325;

#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct Carried {
    format: u32,
    /// The oldest transitions, of an episode whose start the ring buffer had overwritten (so its
    /// reset cannot be replayed): kept whole in `head.bin`, laid out as `buffer.bin`.
    head: usize,
    /// `(episode index, transitions)` after the head, oldest first; `replay.bin` holds their
    /// actions (in [-1, 1], f32 little-endian) in that order.
    episodes: Vec<(u64, usize)>,
    /// Each episode's transitions as the buffer held them, hashed ([`Replay::hash_slot`]): a
    /// rebuild tells from them whether this machine replays them bit for bit.
    hashes: Vec<u64>,
}

/// What a resume from a carried state rebuilt: written to `<out>/rebuilt.json` as well.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Rebuilt {
    /// Transitions in the rebuilt buffer (the head's included).
    pub transitions: usize,
    pub episodes: usize,
    /// Episodes whose replay gave the very transitions the buffer held. All of them: the run
    /// goes on bit for bit, as from the state it was carried from. Fewer: this machine rounds
    /// otherwise; the rebuilt transitions are the env's own, but the run is a new one from here.
    pub identical: usize,
}

/// What [`carry`] wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CarrySummary {
    pub steps: usize,
    pub transitions: usize,
    pub episodes: usize,
    pub head: usize,
    /// Bytes of the carried state on disk.
    pub bytes: u64,
}

fn read_state(dir: &Path) -> Result<State, SacError> {
    let bad = |problem: String| SacError::Resume {
        path: dir.to_path_buf(),
        problem,
    };
    let path = dir.join("state.json");
    let text = std::fs::read(&path).map_err(io_err(&path))?;
    let st: State = serde_json::from_slice(&text).map_err(|e| bad(format!("state.json: {e}")))?;
    if st.format != FORMAT {
        return Err(bad(format!(
            "format {}, this pairlab reads {FORMAT}",
            st.format
        )));
    }
    Ok(st)
}

/// An action in [-1, 1] scaled to the env's Box bounds, `mid + half * a`.
fn scale(a: &[f32], (mid, half): (&[f32], &[f32])) -> Vec<f32> {
    a.iter()
        .zip(mid.iter().zip(half))
        .map(|(x, (m, h))| m + h * x)
        .collect()
}

/// Replays the episode reset from `seed` with `actions` (in [-1, 1], `mid.len()` each, scaled
/// as [`Sac::env_step`] does), handing each transition to `each` as (obs, action, reward,
/// terminated, next obs); it ends early where the env ends the episode or `each` breaks.
fn replay(
    env: &mut dyn Env,
    (mid, half): (&[f32], &[f32]),
    seed: u64,
    actions: &[f32],
    mut each: impl FnMut(&[f64], &[f32], f64, bool, &[f64]) -> ControlFlow<()>,
) -> Result<(), SacError> {
    let mut obs = env.reset(seed);
    for a in actions.chunks(mid.len()) {
        let env_a = scale(a, (mid, half));
        let step = env.step(Action::Box(&env_a))?;
        let flow = each(&obs, a, step.reward, step.terminated, &step.obs);
        if flow.is_break() || step.terminated || step.truncated {
            break;
        }
        obs = step.obs;
    }
    Ok(())
}

fn read_f32s(path: &Path, n: usize) -> Result<Vec<f32>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    if bytes.len() != n * 4 {
        return Err(format!(
            "{} has {} bytes, expected {}",
            path.display(),
            bytes.len(),
            n * 4
        ));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|q| f32::from_le_bytes([q[0], q[1], q[2], q[3]]))
        .collect())
}

impl Replay {
    /// Appends slot `j` of `src` as it is.
    fn push_row(&mut self, src: &Replay, j: usize) {
        let (i, o, a) = (self.pos, self.obs_dim, self.act_dim);
        self.obs[i * o..(i + 1) * o].copy_from_slice(&src.obs[j * o..(j + 1) * o]);
        self.next_obs[i * o..(i + 1) * o].copy_from_slice(&src.next_obs[j * o..(j + 1) * o]);
        self.act[i * a..(i + 1) * a].copy_from_slice(&src.act[j * a..(j + 1) * a]);
        self.rew[i] = src.rew[j];
        self.term[i] = src.term[j];
        self.pos = (self.pos + 1) % self.cap;
        self.len = (self.len + 1).min(self.cap);
    }

    /// Turns a full buffer written from slot 0 into one whose oldest transition is at `pos`.
    fn rotate_to(&mut self, pos: usize) {
        let (o, a) = (self.obs_dim, self.act_dim);
        self.obs.rotate_right(pos * o);
        self.next_obs.rotate_right(pos * o);
        self.act.rotate_right(pos * a);
        self.rew.rotate_right(pos);
        self.term.rotate_right(pos);
        self.pos = pos;
    }
}

impl Sac {
    /// Fills the empty buffer from a carried state's `replay.json`, `replay.bin` and `head.bin`.
    /// Errors are [`SacError::Setting`] problems with the files (the caller names the dir).
    fn rebuild(&mut self, dir: &Path, st: &State) -> Result<Rebuilt, SacError> {
        let bad = SacError::Setting;
        let path = dir.join(CARRIED);
        let text = std::fs::read(&path).map_err(io_err(&path))?;
        let carried: Carried =
            serde_json::from_slice(&text).map_err(|e| bad(format!("{CARRIED}: {e}")))?;
        if carried.format != FORMAT || carried.hashes.len() != carried.episodes.len() {
            return Err(bad(format!(
                "{CARRIED}: format {} with {} hashes for {} episodes (this pairlab reads format \
                 {FORMAT}, a hash per episode)",
                carried.format,
                carried.hashes.len(),
                carried.episodes.len()
            )));
        }
        let steps: usize = carried.episodes.iter().map(|e| e.1).sum();
        let total = carried.head + steps;
        if total != st.buffer_len || total > self.buf.cap {
            return Err(bad(format!(
                "{CARRIED} holds {total} transitions, the state's buffer {} (capacity {})",
                st.buffer_len, self.buf.cap
            )));
        }
        let actions = read_f32s(&dir.join("replay.bin"), steps * self.act_dim).map_err(bad)?;
        if carried.head > 0 {
            let mut head = Replay::new(carried.head, self.obs_dim, self.act_dim);
            head.read(&dir.join("head.bin"), 0, carried.head)
                .map_err(|e| bad(format!("head.bin: {e}")))?;
            for j in 0..carried.head {
                self.buf.push_row(&head, j);
            }
        }
        let (mid, half) = (self.mid.clone(), self.half.clone());
        let mut identical = 0;
        let mut at = 0;
        for (&(index, len), &hash) in carried.episodes.iter().zip(&carried.hashes) {
            let acts = &actions[at * self.act_dim..(at + len) * self.act_dim];
            at += len;
            let first = self.buf.len;
            let seed = self.episode_seed(index);
            let buf = &mut self.buf;
            replay(
                &mut *self.env,
                (&mid, &half),
                seed,
                acts,
                |obs, a, rew, term, next| {
                    buf.add(obs, a, rew, term, next);
                    ControlFlow::Continue(())
                },
            )?;
            let got = (first..self.buf.len).fold(FNV, |h, i| self.buf.hash_slot(i, h));
            if self.buf.len - first == len && got == hash {
                identical += 1;
            }
        }
        let n = carried.episodes.len();
        if identical == n {
            if self.buf.len == self.buf.cap {
                self.buf.rotate_to(st.buffer_pos);
            }
        } else {
            // Replayed otherwise: what the env gave is kept, compact from slot 0 (a replay that
            // ended early leaves the buffer short of full).
            self.buf.pos = self.buf.len % self.buf.cap;
        }
        Ok(Rebuilt {
            transitions: self.buf.len,
            episodes: n,
            identical,
        })
    }
}

/// Carries the SAC run in `run` to another machine: its newest resume state into `to` with the
/// replay buffer not as its transitions (`buffer.bin`, up to 2.9 GB for Humanoid) but as the
/// actions that rebuild them from each episode's reset seed (`replay.bin`, 68 bytes per
/// Humanoid transition, and `replay.json`), beside `state.json` and `nets.safetensors`. Every
/// episode is replayed here first and must give back the transitions the buffer holds, bit for
/// bit; the oldest transitions, when the ring buffer had overwritten their episode's start, are
/// kept as they are (`head.bin`). Written to `to.tmp` and renamed: `to` is whole or untouched.
/// `train sac --resume` from a copy of it rebuilds the buffer ([`Rebuilt`]) and, where this
/// machine replays the episodes bit for bit, goes on exactly as the run would have.
pub fn carry(run: &Path, to: &Path) -> Result<CarrySummary, SacError> {
    let dir = resume_dir(run).ok_or_else(|| SacError::Resume {
        path: run.to_path_buf(),
        problem: "there is no resume state (resume/state.json)".into(),
    })?;
    let bad = |problem: String| SacError::Resume {
        path: dir.clone(),
        problem,
    };
    let st = read_state(&dir)?;
    let buffer = dir.join("buffer.bin");
    if !buffer.is_file() {
        return Err(bad(
            "there is no buffer.bin: the state was carried already (copy it as it is)".into(),
        ));
    }
    let mut s = Sac::new(st.spec, &st.config)?;
    s.buf
        .read(&buffer, st.buffer_pos, st.buffer_len)
        .map_err(&bad)?;
    let (o, len) = (s.obs_dim, st.buffer_len);
    // Runs of transitions that follow each other: an episode ends where one terminates or the
    // next does not start from its next observation.
    let mut runs: Vec<(usize, usize)> = Vec::new();
    let mut start = 0;
    for k in 0..len {
        let i = s.buf.slot(k);
        let ends = k + 1 == len || s.buf.term[i] == 1.0 || {
            let j = s.buf.slot(k + 1);
            s.buf.next_obs[i * o..(i + 1) * o]
                .iter()
                .zip(&s.buf.obs[j * o..(j + 1) * o])
                .any(|(a, b)| a.to_bits() != b.to_bits())
        };
        if ends {
            runs.push((start, k + 1 - start));
            start = k + 1;
        }
    }
    if st.episode.len > 0 && runs.last().map(|r| r.1) != Some(st.episode.len) {
        return Err(bad(format!(
            "the buffer's newest episode has {} transitions, the episode in progress {}",
            runs.last().map_or(0, |r| r.1),
            st.episode.len
        )));
    }
    // The newest run is the episode in progress, or the last one to end.
    let newest = st.next_episode as i128 - if st.episode.len > 0 { 1 } else { 2 };
    let mut head = 0;
    let mut episodes = Vec::new();
    let mut hashes = Vec::new();
    let mut actions: Vec<u8> = Vec::new();
    let (mid, half) = (s.mid.clone(), s.half.clone());
    let a = s.act_dim;
    for (n, &(k0, count)) in runs.iter().enumerate() {
        let index = newest - (runs.len() - 1 - n) as i128;
        let slots: Vec<usize> = (k0..k0 + count).map(|k| s.buf.slot(k)).collect();
        let mut acts = Vec::with_capacity(count * a);
        for &i in &slots {
            acts.extend_from_slice(&s.buf.act[i * a..(i + 1) * a]);
        }
        // Replayed into a scratch buffer and compared slot by slot.
        let mut scratch = Replay::new(count, o, a);
        if index >= 0 {
            let seed = s.episode_seed(index as u64);
            replay(
                &mut *s.env,
                (&mid, &half),
                seed,
                &acts,
                |obs, act, rew, term, next| {
                    scratch.add(obs, act, rew, term, next);
                    ControlFlow::Continue(())
                },
            )?;
        }
        let hash = |b: &Replay, slots: &mut dyn Iterator<Item = usize>| {
            slots.fold(FNV, |h, i| b.hash_slot(i, h))
        };
        let same = scratch.len == count
            && hash(&scratch, &mut (0..count)) == hash(&s.buf, &mut slots.iter().copied());
        if same {
            episodes.push((index as u64, count));
            hashes.push(hash(&s.buf, &mut slots.iter().copied()));
            for x in &acts {
                actions.extend_from_slice(&x.to_le_bytes());
            }
        } else if n == 0 && len == s.buf.cap && runs.len() > 1 {
            head = count;
        } else {
            return Err(bad(format!(
                "episode {index} ({count} transitions in the buffer) does not replay from its \
                 reset seed as the buffer holds it: carry a run on the machine that wrote it"
            )));
        }
    }
    let beside = |ext: &str| {
        let mut p = to.as_os_str().to_owned();
        p.push(ext);
        PathBuf::from(p)
    };
    let tmp = beside(".tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    for f in ["state.json", "nets.safetensors"] {
        std::fs::copy(dir.join(f), tmp.join(f)).map_err(io_err(&dir.join(f)))?;
    }
    let write = |name: &str, bytes: &[u8]| -> Result<(), SacError> {
        let path = tmp.join(name);
        let mut f = std::fs::File::create(&path).map_err(io_err(&path))?;
        f.write_all(bytes).map_err(io_err(&path))?;
        f.sync_all().map_err(io_err(&path))
    };
    write("replay.bin", &actions)?;
    if head > 0 {
        let mut h = Replay::new(head, o, a);
        for k in 0..head {
            h.push_row(&s.buf, s.buf.slot(k));
        }
        h.write(&tmp.join("head.bin"))?;
    }
    let transitions: usize = episodes.iter().map(|e: &(u64, usize)| e.1).sum::<usize>() + head;
    let summary = CarrySummary {
        steps: st.steps,
        transitions,
        episodes: episodes.len(),
        head,
        bytes: 0,
    };
    let carried = Carried {
        format: FORMAT,
        head,
        episodes,
        hashes,
    };
    write(
        CARRIED,
        &serde_json::to_vec(&carried).expect("the carry serialises"),
    )?;
    let old = beside(".old");
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    if to.exists() {
        std::fs::rename(to, &old).map_err(io_err(to))?;
    }
    std::fs::rename(&tmp, to).map_err(io_err(to))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    let mut bytes = 0;
    for e in std::fs::read_dir(to).map_err(io_err(to))? {
        bytes += e.map_err(io_err(to))?.metadata().map_err(io_err(to))?.len();
    }
    Ok(CarrySummary { bytes, ..summary })
}

fn write_json_atomic(path: &Path, value: &impl serde::Serialize) -> Result<(), SacError> {
    let tmp = path.with_extension("json.partial");
    std::fs::write(&tmp, serde_json::to_vec_pretty(value).expect("serialises"))
        .map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

/// Trains SAC on `spec` into `out`: the resume state every `checkpoint_every` steps and at the
/// end, the deterministic actor (`out/config.json`, `out/model.safetensors`) and
/// `out/metrics.json` with it. With `resume`, goes on from `out`'s resume state (refused when
/// there is none, or its settings differ in more than the step count and the cadences); without,
/// refuses an `out` that already has one. `on_log` sees each progress record.
pub fn train_sac(
    spec: EnvSpec,
    c: &SacConfig,
    out: &Path,
    resume: bool,
    mut on_log: impl FnMut(&SacLog) -> ControlFlow<()>,
) -> Result<SacResult, SacError> {
    // It learns from the env's reward: a registered model has none.
    spec.id.native("SAC")?;
    if c.log_every == 0 || c.total_steps == 0 {
        return Err(SacError::Setting(
            "steps and log_every must be at least 1".into(),
        ));
    }
    let existing = resume_dir(out);
    let mut s = match (resume, existing) {
        (true, Some(dir)) => Sac::load(&dir, spec, c)?,
        (true, None) => {
            return Err(SacError::Resume {
                path: out.to_path_buf(),
                problem: "there is no resume state (resume/state.json); start without --resume"
                    .into(),
            });
        }
        (false, Some(dir)) => {
            return Err(SacError::Setting(format!(
                "{} already holds a run's resume state; pass --resume to continue it, or choose \
                 another --out",
                dir.display()
            )));
        }
        (false, None) => Sac::new(spec, c)?,
    };
    s.c.total_steps = c.total_steps;
    s.c.checkpoint_every = c.checkpoint_every;
    s.c.log_every = c.log_every;
    s.c.threads = c.threads;
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    if let Some(r) = &s.rebuilt {
        write_json_atomic(&out.join("rebuilt.json"), r)?;
    }
    let resumed_from = s.steps;
    let t0 = std::time::Instant::now();
    let (mut t_mark, mut s_mark) = (t0, s.steps);
    let save = |s: &Sac| -> Result<(), SacError> {
        let seconds = s.seconds_before + t0.elapsed().as_secs_f64();
        s.save_resume(out, seconds)?;
        s.policy()?.save(out)?;
        write_json_atomic(&out.join("metrics.json"), &s.metrics())
    };
    while s.steps < c.total_steps {
        s.env_step()?;
        if s.steps > c.learning_starts && s.steps > s.refill_until {
            for _ in 0..c.utd {
                s.update()?;
            }
        }
        let end = s.steps == c.total_steps;
        let full = s.steps.is_multiple_of(c.log_every);
        if full || end {
            let now = std::time::Instant::now();
            let sps = (s.steps - s_mark) as f64 / (now - t_mark).as_secs_f64().max(1e-9);
            (t_mark, s_mark) = (now, s.steps);
            let l = if full {
                s.log(sps)
            } else {
                // The last, partial interval: shown, but left open in the resume state.
                let l = s.peek_log(sps);
                s.tail = Some(l.clone());
                l
            };
            if on_log(&l).is_break() {
                save(&s)?;
                return Err(SacError::Cancelled);
            }
        }
        if end || (c.checkpoint_every > 0 && s.steps.is_multiple_of(c.checkpoint_every)) {
            save(&s)?;
            snapshot(&s, out)?;
        }
    }
    if s.steps == resumed_from {
        // Nothing left to run: the outputs are written again from the state.
        save(&s)?;
    }
    Ok(SacResult {
        policy: s.policy()?,
        history: s.metrics(),
        steps: s.steps,
        seconds: s.seconds_before + t0.elapsed().as_secs_f64(),
        resumed_from,
        rebuilt: s.rebuilt.clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::EnvId;

    fn t(v: &[f32], shape: (usize, usize)) -> Tensor {
        Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn squashed_log_prob_is_the_gaussian_minus_the_tanh_jacobian() {
        let (mean, log_std, eps) = ([0.3f64, -1.2], [-0.5f64, 0.7], [0.8f64, -1.5]);
        let ls = t(&log_std.map(|x| x as f32), (1, 2));
        let e = t(&eps.map(|x| x as f32), (1, 2));
        let u: Vec<f64> = (0..2)
            .map(|j| mean[j] + log_std[j].exp() * eps[j])
            .collect();
        let a = t(&[u[0].tanh() as f32, u[1].tanh() as f32], (1, 2));
        let got = squashed_log_prob(&ls, &e, &a)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()[0] as f64;
        // By hand: log N(u; μ, σ) from its definition, and log |d tanh(u)/du| = log(1 - tanh²u).
        let want: f64 = (0..2)
            .map(|j| {
                let s = log_std[j].exp();
                let z = (u[j] - mean[j]) / s;
                let normal = -0.5 * z * z - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
                normal - (1.0 - u[j].tanh().powi(2) + 1e-6).ln()
            })
            .sum();
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
    }

    #[test]
    fn the_target_bootstraps_a_truncation_and_cuts_a_termination() {
        // Row 0: an ordinary step; row 1: truncated (stored as not terminated); row 2: terminated.
        let rew = Tensor::new(&[1.0f32, 2.0, 3.0], &Device::Cpu).unwrap();
        let term = Tensor::new(&[0.0f32, 0.0, 1.0], &Device::Cpu).unwrap();
        let q = Tensor::new(&[10.0f32, 20.0, 30.0], &Device::Cpu).unwrap();
        let logp = Tensor::new(&[-1.0f32, 2.0, 0.5], &Device::Cpu).unwrap();
        let y: Vec<f32> = td_target(&rew, &term, &q, &logp, 0.2, 0.99)
            .unwrap()
            .to_vec1()
            .unwrap();
        let want = [1.0 + 0.99 * (10.0 + 0.2), 2.0 + 0.99 * (20.0 - 0.4), 3.0];
        for (g, w) in y.iter().zip(want) {
            assert!((*g as f64 - w).abs() < 1e-4, "{y:?} vs {want:?}");
        }
    }

    #[test]
    fn a_time_limit_is_stored_as_not_terminated_with_its_real_final_observation() {
        // Pusher-v5 never terminates and truncates at 100 steps; Humanoid-v5 falls (terminates).
        for id in [EnvId::PusherV5, EnvId::HumanoidV5] {
            let c = SacConfig {
                buffer_size: 400,
                learning_starts: 400,
                batch: 8,
                hidden: vec![8],
                ..SacConfig::default()
            };
            let mut s = Sac::new(EnvSpec::new(id), &c).unwrap();
            // A shadow env in lockstep, given the stored actions, says what each step was.
            let mut shadow = s.spec.build().unwrap();
            shadow.reset(s.episode.seed);
            let (o, d) = (s.obs_dim, s.act_dim);
            let (mut truncations, mut terminations) = (0, 0);
            for _ in 0..300 {
                let before: Vec<f32> = s.obs.iter().map(|&x| x as f32).collect();
                s.env_step().unwrap();
                let i = (s.buf.pos + s.buf.cap - 1) % s.buf.cap;
                let a: Vec<f32> = s.buf.act[i * d..(i + 1) * d]
                    .iter()
                    .zip(s.mid.iter().zip(&s.half))
                    .map(|(x, (m, h))| m + h * x)
                    .collect();
                let step = shadow.step(Action::Box(&a)).unwrap();
                let real: Vec<f32> = step.obs.iter().map(|&x| x as f32).collect();
                assert_eq!(&s.buf.obs[i * o..(i + 1) * o], &before[..]);
                assert_eq!(&s.buf.next_obs[i * o..(i + 1) * o], &real[..], "{id}");
                assert_eq!(s.buf.term[i], if step.terminated { 1.0 } else { 0.0 });
                if step.terminated || step.truncated {
                    truncations += (step.truncated && !step.terminated) as usize;
                    terminations += step.terminated as usize;
                    assert_eq!(s.episode.len, 0, "a new episode started");
                    shadow.reset(s.episode.seed);
                }
            }
            match id {
                EnvId::PusherV5 => assert_eq!((truncations, terminations), (3, 0)),
                _ => assert!(terminations >= 2, "{terminations}"),
            }
        }
    }

    /// The actor's gradients from the critics run side by side equal those of the one graph
    /// `mean(α log π - min(Q1, Q2))` (to float rounding), ties included, on one thread or two.
    #[test]
    fn the_actor_gradient_side_by_side_is_the_one_graphs() {
        let dev = Device::Cpu;
        let mut rng = NpRandom::from_seed(7);
        let (obs_dim, act_dim, n) = (5, 3, 16);
        let actor = Actor {
            net: Mlp::new(&[obs_dim, 8, 2 * act_dim], &mut rng, &dev).unwrap(),
            act_dim,
            log_std_min: -20.0,
            log_std_max: 2.0,
        };
        let q1 = Mlp::new(&[obs_dim + act_dim, 8, 1], &mut rng, &dev).unwrap();
        let q2 = Mlp::new(&[obs_dim + act_dim, 8, 1], &mut rng, &dev).unwrap();
        let draw = |rng: &mut NpRandom, k: usize| -> Vec<f32> {
            (0..k).map(|_| rng.uniform(-1.0, 1.0) as f32).collect()
        };
        let obs = t(&draw(&mut rng, n * obs_dim), (n, obs_dim));
        let eps = t(&draw(&mut rng, n * act_dim), (n, act_dim));
        for tie in [false, true] {
            // With `tie`, both critics are one network: every row is a tie.
            let critics = [q1.tensors(), if tie { q1.tensors() } else { q2.tensors() }];
            let (pi, logp) = actor.sample(&obs, &eps, true).unwrap();
            let alpha = 0.3;
            let qa = q_value(&critics[0], &obs, &pi).unwrap();
            let qb = q_value(&critics[1], &obs, &pi).unwrap();
            let one = (logp.affine(alpha, 0.0).unwrap() - qa.minimum(&qb).unwrap())
                .unwrap()
                .mean_all()
                .unwrap();
            let want = one.backward().unwrap();
            for threads in [1, 2] {
                let (loss, got) =
                    actor_loss_grads(&pi, &logp, &obs, &critics, alpha, threads).unwrap();
                let (l0, l1) = (
                    one.to_scalar::<f32>().unwrap(),
                    loss.to_scalar::<f32>().unwrap(),
                );
                assert!((l0 - l1).abs() < 1e-6, "loss {l0} vs {l1}");
                for v in actor.net.vars() {
                    let a: Vec<f32> = want
                        .get(v.as_tensor())
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1()
                        .unwrap();
                    let b: Vec<f32> = got
                        .get(v.as_tensor())
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1()
                        .unwrap();
                    for (x, y) in a.iter().zip(&b) {
                        assert!(
                            (x - y).abs() <= 1e-6 * (1.0 + x.abs()),
                            "{x} vs {y} (tie {tie})"
                        );
                    }
                }
                for c in critics.iter().flatten() {
                    assert!(got.get(&c.0).is_none(), "a critic got a gradient");
                }
            }
        }
    }

    #[test]
    fn adam_is_pytorchs() {
        // Two steps of p = 1 with gradients 0.5 then -0.25, lr 0.1, worked by hand in f64.
        let mut opt = Adam::new(&[1], 0.1);
        let mut p = [1.0f32];
        opt.step_slices(&mut [&mut p[..]], &[&[0.5][..]]);
        // m = 0.05, v = 0.00025; m̂ = 0.5, √v̂ = 0.5: p = 1 - 0.1 · 0.5 / 0.5.
        assert!((p[0] as f64 - 0.9).abs() < 1e-6, "{}", p[0]);
        opt.step_slices(&mut [&mut p[..]], &[&[-0.25][..]]);
        let (m, v): (f64, f64) = (0.9 * 0.05 + 0.1 * -0.25, 0.999 * 0.00025 + 0.001 * 0.0625);
        let (bc1, bc2) = (1.0 - 0.9f64.powi(2), 1.0 - 0.999f64.powi(2));
        let want = 0.9 - 0.1 / bc1 * m / (v.sqrt() / bc2.sqrt() + 1e-8);
        assert!((p[0] as f64 - want).abs() < 1e-6, "{} vs {want}", p[0]);
    }

    #[test]
    fn the_exported_policy_acts_as_the_actors_squashed_mean() {
        let c = SacConfig {
            buffer_size: 64,
            learning_starts: 32,
            batch: 32,
            hidden: vec![16, 16],
            ..SacConfig::default()
        };
        let mut s = Sac::new(EnvSpec::new(EnvId::HumanoidV5), &c).unwrap();
        for _ in 0..40 {
            s.env_step().unwrap();
        }
        s.update().unwrap();
        let p = s.policy().unwrap();
        let dir = tempfile::tempdir().unwrap();
        p.save(dir.path()).unwrap();
        let p = crate::policy::Policy::load(dir.path()).unwrap();
        let obs = s.obs.clone();
        let got = p
            .act(
                &obs,
                &mut Vec::new(),
                1.0,
                true,
                &mut NpRandom::from_seed(0),
            )
            .unwrap();
        let o = Tensor::from_vec(
            obs.iter().map(|&x| x as f32).collect(),
            (1, s.obs_dim),
            &Device::Cpu,
        )
        .unwrap();
        let (mean, _) = s.actor.dist(&o, false).unwrap();
        let want: Vec<f32> = mean
            .tanh()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .zip(s.mid.iter().zip(&s.half))
            .map(|(x, (m, h))| m + h * x)
            .collect();
        assert_eq!(got, want);
        assert!(got.iter().all(|a| a.abs() <= 0.4));
    }
}
