//! Direct Preference Optimization of a Gaussian policy on labeled trajectory pairs, in three
//! variants. With `Δ` the margin a pair's loss sees and `log π(y)` the log-likelihood of a whole
//! trajectory, `Σ_t log π(a_t | o_t)`:
//!
//! - `ref` (Rafailov et al.): `Δ = β [(log π(y_w) − log π_ref(y_w)) − (log π(y_l) − log π_ref(y_l))]`,
//!   with the base policy frozen as π_ref;
//! - `ref-free` (the paper's loss, Meng et al.): `Δ = β (log π(y_w) − log π(y_l))`;
//! - `regularized` (the fix the paper proposes for its instability, named here
//!   **KL-anchored reference-free DPO**): the `ref-free` loss plus
//!   `λ · mean_s KL(π_base(·|s) ‖ π(·|s))` over the states of the batch's trajectories, computed
//!   in closed form for the two diagonal Gaussians.
//!
//! The base policy is a Gaussian MLP or a Gaussian GRU. For the GRU, `log π(a_t | o_1..t)`
//! comes from one forward pass over each whole trajectory, the hidden state carried from zero at
//! reset through every step (not BC's windows); a batch's trajectories are padded to the longest
//! and masked.
//!
//! The loss of a pair is `−log σ(Δ)` (a tie: `−½ log σ(Δ) − ½ log σ(−Δ)`), with a numerically
//! stable log-sigmoid: trajectory log-likelihoods over 1000 steps reach thousands; or IPO's
//! bounded `(Δ/β − 1/(2β))²` (a tie: `(Δ/β)²`), which cannot be lowered without end by pushing the
//! margin.
//!
//! What keeps DPO from making a policy worse unnoticed:
//! - `length_norm`: a trajectory's log-likelihood is the mean over its counted steps, not the
//!   sum, so the margin does not grow with the length and β means the same in every env (the
//!   summed margin over 100 steps × 7 dims saturates σ at β = 0.3);
//! - the log-std is frozen by default: with pairs of different lengths the summed margin holds
//!   `−(T_w − T_l) Σ log σ`, which shrinking σ lowers by itself;
//! - in a branch pair (`noise_window` set), only the window's steps count: outside it both
//!   trajectories are the base's own mean actions, whose likelihood says nothing of the label;
//! - in a segment pair (`data::segment`), only the shown steps count: the labeler judged those
//!   (a GRU's hidden state still runs from reset through the steps before them);
//! - the KL anchor is on the margin's scale: `λ · β · KL_traj`, `KL_traj` weighted over the
//!   trajectory's states so that its total weight is the log-likelihood's (the window's length
//!   summed, 1 length-normalised), averaged over the batch's trajectories;
//! - epoch 0 (the base itself) is always a candidate, and the kept epoch is the one with the
//!   best evaluation return on the selection seeds; with no evaluation, the last epoch is kept
//!   (never one chosen by DPO loss, which can fall while the return collapses).

use std::ops::ControlFlow;
use std::path::Path;

use candle_core::{Device, Tensor};
use candle_nn::ParamsAdamW;

use super::adamw::AdamW;

use super::eval::{EvalConfig, EvalSummary, evaluate_net};
use crate::data::prefs::LoadedPair;
use crate::data::trajectory::{Actions, Trajectory};
use crate::policy::{Policy, PolicyError, gaussian_log_prob};
use crate::rollout::RolloutError;
use crate::sim::rng::NpRandom;

pub mod resume;
mod view;
pub use view::DpoView;
pub(crate) use view::serde_module as dpo_view_serde;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Variant {
    #[serde(rename = "ref")]
    Ref,
    #[serde(rename = "ref-free")]
    RefFree,
    #[serde(rename = "regularized")]
    Regularized,
}

crate::serde_names!(Variant, "DPO variant");

/// The per-pair loss.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DpoLoss {
    /// `−log σ(Δ)`, the DPO loss.
    #[default]
    Sigmoid,
    /// IPO (Azar et al.): `(Δ/β − 1/(2β))²`, a bounded target for the margin.
    Ipo,
}

crate::serde_names!(DpoLoss, "DPO loss");

/// DPO's settings: each field's default is in `impl Default` below, and the CLI (`train dpo`),
/// the `train_dpo` job and the admin form take theirs from it.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, clap::Args)]
#[serde(default)]
pub struct DpoConfig {
    /// ref, ref-free (the paper's) or regularized (ref-free + lambda * KL to the base).
    #[arg(long, default_value_t = DpoConfig::default().variant)]
    pub variant: Variant,
    /// Inverse temperature of the preference model (the paper's fine grid: 0.15 to 0.5).
    #[arg(long, default_value_t = DpoConfig::default().beta)]
    pub beta: f64,
    /// Adam learning rate (the paper's fine grid: 3.5e-6 to 7e-6).
    #[arg(long, default_value_t = DpoConfig::default().lr)]
    pub lr: f64,
    /// Passes over the pairs (the paper stopped at 10: validation got worse after that).
    #[arg(long, default_value_t = DpoConfig::default().epochs)]
    pub epochs: usize,
    /// Pairs per optimizer step (the paper's step counts imply 1).
    #[arg(long, default_value_t = DpoConfig::default().batch)]
    pub batch: usize,
    /// Weight of the KL anchor (regularized only), on the margin's scale: the loss adds
    /// `λ β KL_traj` (module docs), so λ = 1 makes a nat of KL cost what a nat of margin earns
    /// at the DPO loss's steepest.
    #[arg(long, default_value_t = DpoConfig::default().lambda)]
    pub lambda: f64,
    /// The per-pair loss: sigmoid (DPO) or ipo (a bounded squared loss on the margin).
    #[arg(long, default_value_t = DpoConfig::default().loss)]
    pub loss: DpoLoss,
    /// Log-likelihoods as means over the counted steps instead of sums (`--summed` turns it
    /// off, as the paper).
    #[arg(long = "summed", action = clap::ArgAction::SetFalse)]
    pub length_norm: bool,
    /// Train the log-std too (default: frozen at the base's).
    #[arg(long)]
    pub train_log_std: bool,
    /// In a branch pair only the noise window's steps count (default; `--all-steps`: every
    /// step).
    #[arg(long = "all-steps", action = clap::ArgAction::SetFalse)]
    pub window_only: bool,
    /// Scale each step's gradient down to this global norm where it is larger (none by
    /// default). A GRU base backpropagates through whole ~1,000-step Humanoid episodes, where
    /// a larger learning rate without it diverged (docs/results.md).
    #[arg(long)]
    pub max_grad_norm: Option<f64>,
    /// Share of pairs held out for validation loss and accuracy.
    #[arg(long, default_value_t = DpoConfig::default().val_frac)]
    pub val_frac: f64,
    /// Episodes of the per-epoch evaluation in the env, on seeds `eval_seed..`, which choose
    /// the kept epoch (0 included: the base). 0: no evaluation, the last epoch is kept.
    #[arg(long, default_value_t = DpoConfig::default().eval_episodes)]
    pub eval_episodes: usize,
    /// First selection seed; keep it apart from the seeds of any final evaluation.
    #[arg(long, default_value_t = DpoConfig::default().eval_seed)]
    pub eval_seed: u64,
    /// Seeds the split and the batch order.
    #[arg(long, default_value_t = DpoConfig::default().seed)]
    pub seed: u64,
}

/// The defaults are the settings measured to improve the shipped Pusher base on held-out seeds
/// (docs/results.md): KL-anchored DPO on per-step log-likelihoods, batches of 64 and a small
/// step, every epoch (0 included) a candidate chosen on 200 selection episodes. The paper's own
/// settings (ref-free, β 0.3, lr 5e-6, batch 1, summed log-likelihoods) are in
/// `DpoConfig::paper()`.
impl Default for DpoConfig {
    fn default() -> Self {
        DpoConfig {
            variant: Variant::Regularized,
            beta: 1.0,
            lr: 1e-5,
            epochs: 10,
            batch: 64,
            lambda: 10.0,
            loss: DpoLoss::Sigmoid,
            length_norm: true,
            train_log_std: false,
            window_only: true,
            max_grad_norm: None,
            val_frac: 0.1,
            eval_episodes: 200,
            eval_seed: 1_000_000,
            seed: 0,
        }
    }
}

/// A DPO setting outside what training can run with, named with its value.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct BadSetting(pub String);

impl DpoConfig {
    /// The settings' own checks, one message per problem: what `train_dpo` runs first, what
    /// `train dpo` checks before it reads any pair and what the DPO jobs check before they
    /// are queued.
    pub fn validate(&self) -> Result<(), BadSetting> {
        let bad = |m: String| Err(BadSetting(m));
        if self.epochs == 0 || self.batch == 0 {
            return bad("epochs and batch must be at least 1".into());
        }
        if !(self.beta > 0.0 && self.beta.is_finite() && self.lr > 0.0 && self.lr.is_finite()) {
            return bad(format!(
                "beta and lr must be > 0 (beta {}, lr {})",
                self.beta, self.lr
            ));
        }
        if !(self.lambda >= 0.0 && self.lambda.is_finite()) {
            return bad(format!("lambda must be >= 0, got {}", self.lambda));
        }
        if !(0.0..1.0).contains(&self.val_frac) {
            return bad(format!("val_frac must be in [0, 1), got {}", self.val_frac));
        }
        if let Some(m) = self.max_grad_norm
            && !(m > 0.0 && m.is_finite())
        {
            return bad(format!("max_grad_norm must be > 0, got {m}"));
        }
        Ok(())
    }

    /// `self`'s settings where `given(field)` (a flag given on the command line), `preset`'s
    /// elsewhere: `train dpo --paper --lr 1e-5` is the paper's settings with that lr.
    pub fn over(self, preset: DpoConfig, given: impl Fn(&str) -> bool) -> Result<Self, DpoError> {
        let bad = |e: serde_json::Error| DpoError::Setting(e.to_string());
        let mine = serde_json::to_value(&self).map_err(bad)?;
        let mut out = serde_json::to_value(&preset).map_err(bad)?;
        if let (Some(mine), Some(out)) = (mine.as_object(), out.as_object_mut()) {
            for (k, v) in mine {
                if given(k) {
                    out.insert(k.clone(), v.clone());
                }
            }
        }
        serde_json::from_value(out).map_err(bad)
    }

    /// The paper's Pusher settings: reference-free, β 0.3, lr 5e-6, 10 epochs, batch 1, summed
    /// log-likelihoods (with this crate's safeguards: frozen log-std, epoch 0 a candidate).
    pub fn paper() -> Self {
        DpoConfig {
            variant: Variant::RefFree,
            beta: 0.3,
            lr: 5e-6,
            batch: 1,
            lambda: 0.0,
            length_norm: false,
            ..DpoConfig::default()
        }
    }
}

/// `grads` of `vars` scaled by `max / norm` where their global L2 norm is above `max`.
fn clip_grad_norm(
    mut grads: candle_core::backprop::GradStore,
    vars: &[candle_core::Var],
    max: f64,
) -> Result<candle_core::backprop::GradStore, DpoError> {
    let mut sq = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
    }
    let norm = sq.sqrt();
    if norm > max {
        let scale = max / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), g.affine(scale, 0.0)?);
            }
        }
    }
    Ok(grads)
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct DpoEpoch {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_loss: Option<f64>,
    /// Share of validation pairs (ties left out) whose margin favours the chosen trajectory.
    pub val_accuracy: Option<f64>,
    /// Mean of `Δ / β` on the validation pairs: the log-likelihood (ratio) margin.
    pub val_margin: Option<f64>,
    pub eval: Option<EvalSummary>,
}

#[derive(Debug, thiserror::Error)]
pub enum DpoError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Eval(#[from] RolloutError),
    #[error("pair {pair}: {problem}")]
    Pair { pair: String, problem: String },
    #[error("bad setting: {0}")]
    Setting(String),
    #[error("{0}")]
    Save(String),
    /// The callback asked to stop (a cancelled job).
    #[error("cancelled")]
    Cancelled,
}

/// A trajectory's first T observations and its T actions, as f32 rows, with the weight of each
/// step's log-likelihood (`lp_w`: 1 on a counted step, `1/n` length-normalised, 0 outside a
/// branch pair's noise window) and the weight of each state's KL (`kl_w`: the same total
/// weight spread evenly over all T states).
struct Rows {
    obs: Vec<f32>,
    act: Vec<f32>,
    len: usize,
    lp_w: Vec<f32>,
    kl_w: f32,
}

/// `segment`: a segment pair's shown steps, the only ones counted (intersected with the noise
/// window where that counts too).
fn rows(
    t: &Trajectory,
    segment: Option<[usize; 2]>,
    pair: &str,
    c: &DpoConfig,
) -> Result<Rows, DpoError> {
    let Actions::Box(actions) = &t.actions else {
        return Err(DpoError::Pair {
            pair: pair.into(),
            problem: "discrete actions: DPO here needs a Box action space".into(),
        });
    };
    let len = actions.len();
    let [start, end] = match (c.window_only, t.noise_window) {
        (true, Some(w)) => w,
        _ => [0, len],
    };
    let [start, end] = match segment {
        Some([s, e]) => [start.max(s), end.min(e).max(start.max(s))],
        None => [start, end],
    };
    let counted = end.saturating_sub(start);
    let w = if c.length_norm {
        1.0 / counted.max(1) as f32
    } else {
        1.0
    };
    let mut lp_w = vec![0f32; len];
    lp_w[start.min(len)..end.min(len)].fill(w);
    let total = if counted == 0 {
        0.0
    } else {
        w * counted as f32
    };
    let mut r = Rows {
        obs: Vec::with_capacity(len * t.observations.first().map_or(0, Vec::len)),
        act: Vec::with_capacity(len * actions.first().map_or(0, Vec::len)),
        len,
        lp_w,
        kl_w: if len == 0 { 0.0 } else { total / len as f32 },
    };
    for (o, a) in t.observations.iter().zip(actions) {
        r.obs.extend(o.iter().map(|&x| x as f32));
        r.act.extend_from_slice(a);
    }
    Ok(r)
}

/// A pair ready for training: rows of both trajectories, and the frozen base policy's
/// log-likelihoods and means on them.
struct PreparedPair {
    id: String,
    tie: bool,
    chosen: Rows,
    rejected: Rows,
    ref_logp: [f32; 2],
    /// Base policy means for chosen then rejected rows, [rows, act_dim] flattened.
    ref_mean: Vec<f32>,
}

/// `sum_t log pi(a_t | o_t)` of a whole trajectory under either architecture, in one batched
/// call (a GRU from h = 0 at reset over the whole episode, as rollouts run it); for selecting
/// pairs by the policy's own uncertainty.
pub fn trajectory_log_prob(policy: &Policy, t: &Trajectory) -> Result<f64, DpoError> {
    let whole = DpoConfig {
        window_only: false,
        length_norm: false,
        ..DpoConfig::default()
    };
    let r = rows(t, None, "selection", &whole)?;
    if r.len == 0 {
        return Ok(0.0);
    }
    let od = r.obs.len() / r.len;
    let ad = r.act.len() / r.len;
    let lp = match policy {
        Policy::Mlp(net) => net.log_prob(
            &Tensor::from_vec(r.obs, (r.len, od), &Device::Cpu)?,
            &Tensor::from_vec(r.act, (r.len, ad), &Device::Cpu)?,
        )?,
        Policy::Gru(g) => g.log_prob(
            &Tensor::from_vec(r.obs, (1, r.len, od), &Device::Cpu)?,
            &Tensor::from_vec(r.act, (1, r.len, ad), &Device::Cpu)?,
        )?,
    };
    Ok(lp
        .to_dtype(candle_core::DType::F64)?
        .sum_all()?
        .to_scalar::<f64>()?)
}

/// Numerically stable `log σ(x) = −(relu(−x) + ln(1 + e^{−|x|}))`.
pub fn log_sigmoid(x: &Tensor) -> candle_core::Result<Tensor> {
    let soft = (x.abs()?.neg()?.exp()? + 1.0)?.log()?;
    (x.neg()?.relu()? + soft)?.neg()
}

/// A batch's tensors: the trajectories in the order chosen, rejected, chosen, ..., laid out for
/// the base policy's architecture.
struct Batch {
    /// MLP: all rows `[rows, obs_dim]`; GRU: `[2B, T_max, obs_dim]`, zero-padded.
    obs: Tensor,
    act: Tensor,
    layout: Layout,
    ref_logp_w: Tensor,
    ref_logp_l: Tensor,
    ref_mean: Tensor,
    tie: Tensor,
    ties: Vec<bool>,
}

/// How per-step values become per-trajectory ones: `lp` weighs the log-likelihoods, `kl` the
/// KL terms (both zero on padding).
enum Layout {
    /// `[2B, rows]` matrices that sum each trajectory's rows with its weights.
    Rows { lp: Tensor, kl: Tensor },
    /// `[2B, T_max]` weights of each trajectory's steps.
    Padded { lp: Tensor, kl: Tensor },
}

impl Layout {
    /// Per-trajectory weighted sums `[2B]` of per-step values (`[rows]` or `[2B, T_max]`).
    fn sum(&self, per_step: &Tensor, kl: bool) -> candle_core::Result<Tensor> {
        match self {
            Layout::Rows { lp, kl: k } => {
                let m = if kl { k } else { lp };
                m.matmul(&per_step.unsqueeze(1)?)?.squeeze(1)
            }
            Layout::Padded { lp, kl: k } => {
                let m = if kl { k } else { lp };
                (per_step * m)?.sum(1)
            }
        }
    }
}

fn batch(
    pairs: &[&PreparedPair],
    obs_dim: usize,
    act_dim: usize,
    recurrent: bool,
    dev: &Device,
) -> Result<Batch, DpoError> {
    if recurrent {
        return padded_batch(pairs, obs_dim, act_dim, dev);
    }
    let total: usize = pairs.iter().map(|p| p.chosen.len + p.rejected.len).sum();
    let (mut obs, mut act, mut mean) = (Vec::new(), Vec::new(), Vec::new());
    let mut lp = vec![0f32; 2 * pairs.len() * total];
    let mut kl = vec![0f32; 2 * pairs.len() * total];
    let mut row = 0;
    for (k, p) in pairs.iter().enumerate() {
        for (j, r) in [&p.chosen, &p.rejected].into_iter().enumerate() {
            obs.extend_from_slice(&r.obs);
            act.extend_from_slice(&r.act);
            let at = (2 * k + j) * total + row;
            lp[at..at + r.len].copy_from_slice(&r.lp_w);
            kl[at..at + r.len].fill(r.kl_w);
            row += r.len;
        }
        mean.extend_from_slice(&p.ref_mean);
    }
    let b = pairs.len();
    Ok(Batch {
        obs: Tensor::from_vec(obs, (total, obs_dim), dev)?,
        act: Tensor::from_vec(act, (total, act_dim), dev)?,
        layout: Layout::Rows {
            lp: Tensor::from_vec(lp, (2 * b, total), dev)?,
            kl: Tensor::from_vec(kl, (2 * b, total), dev)?,
        },
        ref_mean: Tensor::from_vec(mean, (total, act_dim), dev)?,
        ..pair_tensors(pairs, dev)?
    })
}

/// A batch for a recurrent policy: each trajectory one sequence, zero-padded to the longest (the
/// padding comes after the real steps, so it changes none of their outputs) and masked.
fn padded_batch(
    pairs: &[&PreparedPair],
    obs_dim: usize,
    act_dim: usize,
    dev: &Device,
) -> Result<Batch, DpoError> {
    let n = 2 * pairs.len();
    let t_max = pairs
        .iter()
        .map(|p| p.chosen.len.max(p.rejected.len))
        .max()
        .unwrap_or(0);
    let mut obs = vec![0f32; n * t_max * obs_dim];
    let mut act = vec![0f32; n * t_max * act_dim];
    let mut mean = vec![0f32; n * t_max * act_dim];
    let mut lp = vec![0f32; n * t_max];
    let mut kl = vec![0f32; n * t_max];
    for (k, p) in pairs.iter().enumerate() {
        let (mean_w, mean_l) = p.ref_mean.split_at(p.chosen.len * act_dim);
        for (j, (r, m)) in [(&p.chosen, mean_w), (&p.rejected, mean_l)]
            .into_iter()
            .enumerate()
        {
            let seq = 2 * k + j;
            let at = |width: usize| seq * t_max * width..(seq * t_max + r.len) * width;
            obs[at(obs_dim)].copy_from_slice(&r.obs);
            act[at(act_dim)].copy_from_slice(&r.act);
            mean[at(act_dim)].copy_from_slice(m);
            lp[at(1)].copy_from_slice(&r.lp_w);
            kl[at(1)].fill(r.kl_w);
        }
    }
    Ok(Batch {
        obs: Tensor::from_vec(obs, (n, t_max, obs_dim), dev)?,
        act: Tensor::from_vec(act, (n, t_max, act_dim), dev)?,
        layout: Layout::Padded {
            lp: Tensor::from_vec(lp, (n, t_max), dev)?,
            kl: Tensor::from_vec(kl, (n, t_max), dev)?,
        },
        ref_mean: Tensor::from_vec(mean, (n, t_max, act_dim), dev)?,
        ..pair_tensors(pairs, dev)?
    })
}

/// The per-pair parts of a batch (reference log-likelihoods, ties); the rest left empty.
fn pair_tensors(pairs: &[&PreparedPair], dev: &Device) -> Result<Batch, DpoError> {
    let b = pairs.len();
    let empty = Tensor::zeros(0, candle_core::DType::F32, dev)?;
    Ok(Batch {
        obs: empty.clone(),
        act: empty.clone(),
        layout: Layout::Rows {
            lp: empty.clone(),
            kl: empty.clone(),
        },
        ref_mean: empty,
        ref_logp_w: Tensor::from_vec(pairs.iter().map(|p| p.ref_logp[0]).collect(), b, dev)?,
        ref_logp_l: Tensor::from_vec(pairs.iter().map(|p| p.ref_logp[1]).collect(), b, dev)?,
        tie: Tensor::from_vec(
            pairs
                .iter()
                .map(|p| if p.tie { 1f32 } else { 0.0 })
                .collect(),
            b,
            dev,
        )?,
        ties: pairs.iter().map(|p| p.tie).collect(),
    })
}

/// Per-pair margins Δ `[B]` (β times the log-likelihood (ratio) margin) and the batch loss.
fn loss(
    net: &Policy,
    base_log_std: &Tensor,
    b: &Batch,
    c: &DpoConfig,
) -> Result<(Tensor, Tensor), DpoError> {
    let mean = means(net, &b.obs)?; // [rows, act] or [2B, T_max, act]
    let lp = gaussian_log_prob(&mean, net.log_std(), &b.act)?; // [rows] or [2B, T_max]
    let per_traj = b.layout.sum(&lp, false)?; // [2B]
    let n = b.ties.len();
    let pair = per_traj.reshape((n, 2))?;
    let (lw, ll) = (
        pair.narrow(1, 0, 1)?.squeeze(1)?,
        pair.narrow(1, 1, 1)?.squeeze(1)?,
    );
    let margin = match c.variant {
        Variant::Ref => ((lw - &b.ref_logp_w)? - (ll - &b.ref_logp_l)?)?,
        Variant::RefFree | Variant::Regularized => (lw - ll)?,
    };
    let delta = margin.affine(c.beta, 0.0)?;
    let per_pair = match c.loss {
        DpoLoss::Sigmoid => {
            // −[(1 − ½tie) log σ(Δ) + ½tie log σ(−Δ)]
            let half_tie = b.tie.affine(0.5, 0.0)?;
            let w_pos = half_tie.affine(-1.0, 1.0)?;
            ((log_sigmoid(&delta)? * &w_pos)? + (log_sigmoid(&delta.neg()?)? * &half_tie)?)?
                .neg()?
        }
        DpoLoss::Ipo => {
            // (margin − (1 − tie) / (2β))²
            let target = b.tie.affine(-1.0, 1.0)?.affine(0.5 / c.beta, 0.0)?;
            (&margin - target)?.sqr()?
        }
    };
    let mut total = per_pair.mean_all()?;
    if c.variant == Variant::Regularized && c.lambda > 0.0 {
        // KL(N(μ_b, σ_b) ‖ N(μ, σ)) per state, summed over action dims, weighted per trajectory
        // like its log-likelihood, averaged over the batch's trajectories.
        let ls = net.log_std();
        let var = ls.affine(2.0, 0.0)?.exp()?; // σ²
        let base_var = base_log_std.affine(2.0, 0.0)?.exp()?;
        let sq = (&b.ref_mean - &mean)?.sqr()?;
        let ratio = sq
            .broadcast_add(&base_var)?
            .broadcast_div(&var.affine(2.0, 0.0)?)?;
        let kl = ratio
            .broadcast_add(&(ls - base_log_std)?)?
            .affine(1.0, -0.5)?;
        let kl = kl.sum(kl.rank() - 1)?;
        let kl = b.layout.sum(&kl, true)?.mean_all()?;
        total = (total + kl.affine(c.lambda * c.beta, 0.0)?)?;
    }
    Ok((delta, total))
}

/// Action means of `net` for a batch's observations: rows for an MLP, whole zero-started
/// sequences for a GRU.
fn means(net: &Policy, obs: &Tensor) -> Result<Tensor, DpoError> {
    Ok(match net {
        Policy::Mlp(m) => m.mean(obs)?,
        Policy::Gru(g) => g.episode_means(obs)?,
    })
}

/// A trajectory's (weighted) log-likelihood and per-step means under the frozen base policy.
fn reference(
    base: &Policy,
    r: &Rows,
    obs_dim: usize,
    act_dim: usize,
    dev: &Device,
) -> Result<(f32, Vec<f32>), DpoError> {
    let (o, a) = match base {
        Policy::Mlp(_) => (
            Tensor::from_vec(r.obs.clone(), (r.len, obs_dim), dev)?,
            Tensor::from_vec(r.act.clone(), (r.len, act_dim), dev)?,
        ),
        Policy::Gru(_) => (
            Tensor::from_vec(r.obs.clone(), (1, r.len, obs_dim), dev)?,
            Tensor::from_vec(r.act.clone(), (1, r.len, act_dim), dev)?,
        ),
    };
    let mean = means(base, &o)?;
    let lp: Vec<f32> = gaussian_log_prob(&mean, base.log_std(), &a)?
        .flatten_all()?
        .to_vec1()?;
    let logp = lp.iter().zip(&r.lp_w).map(|(l, w)| l * w).sum();
    Ok((logp, mean.flatten_all()?.to_vec1::<f32>()?))
}

/// Loss, accuracy (ties left out) and mean margin `Δ/β` of the pairs `idx`, without training.
fn measure(
    net: &Policy,
    base_log_std: &Tensor,
    prepared: &[PreparedPair],
    idx: &[usize],
    c: &DpoConfig,
    dims: (usize, usize, bool),
) -> Result<(f64, Option<f64>, f64), DpoError> {
    let (obs_dim, act_dim, recurrent) = dims;
    let (mut ls, mut correct, mut decided, mut margin) = (0.0, 0usize, 0usize, 0.0);
    for chunk in idx.chunks(64) {
        let ps: Vec<&PreparedPair> = chunk.iter().map(|&i| &prepared[i]).collect();
        let b = batch(&ps, obs_dim, act_dim, recurrent, &Device::Cpu)?;
        let (delta, l) = loss(net, base_log_std, &b, c)?;
        ls += l.to_scalar::<f32>()? as f64 * ps.len() as f64;
        for (d, tie) in delta.to_vec1::<f32>()?.into_iter().zip(&b.ties) {
            margin += d as f64 / c.beta;
            if !tie {
                decided += 1;
                correct += (d > 0.0) as usize;
            }
        }
    }
    let n = idx.len().max(1) as f64;
    Ok((
        ls / n,
        (decided > 0).then(|| correct as f64 / decided as f64),
        margin / n,
    ))
}

/// Trains from `base` (a behaviour-cloned policy: Gaussian MLP or GRU) on `pairs`; returns the
/// kept epoch's network (0: the base itself), the history (epoch 0 first: the base, measured
/// before any step) and the kept epoch. `on_epoch` sees each epoch as it ends.
pub fn train_dpo(
    base_path: &Path,
    pairs: &[LoadedPair],
    c: &DpoConfig,
    threads: Option<usize>,
    on_epoch: impl FnMut(&DpoEpoch) -> ControlFlow<()>,
) -> Result<(Policy, Vec<DpoEpoch>, usize), DpoError> {
    let mut save = |_: &[u8]| Ok(());
    let mut note = |_: String| {};
    let r = Resumable {
        from: None,
        save: &mut save,
        note: &mut note,
    };
    train_dpo_resumable(base_path, pairs, c, threads, r, on_epoch)
}

/// What makes a DPO run resumable: a state to go on from, and where each epoch's state goes.
pub struct Resumable<'a> {
    /// A state an earlier run of the same settings, pairs and base saved
    /// ([`resume::DpoState`]); one of another run, or unreadable, is noted and not used.
    pub from: Option<Vec<u8>>,
    /// Gets the state after each epoch but the last; an error stops the run with it.
    pub save: &'a mut dyn FnMut(&[u8]) -> Result<(), String>,
    /// Told how the run starts when it was given a state: resumed after which epoch, or why not.
    pub note: &'a mut dyn FnMut(String),
}

/// The run `c` on `prepared` names: its settings and, per pair, its id, tie and the reference
/// log-likelihoods of both trajectories (which depend on the base's weights and on every
/// observation and action), hashed.
fn run_key(c: &DpoConfig, prepared: &[PreparedPair]) -> String {
    use sha2::Digest;
    let mut h = sha2::Sha256::new();
    h.update(serde_json::to_string(c).unwrap_or_default().as_bytes());
    for p in prepared {
        h.update(p.id.as_bytes());
        h.update([p.tie as u8, 0]);
        for l in p.ref_logp {
            h.update(l.to_bits().to_le_bytes());
        }
        h.update((p.chosen.len as u64).to_le_bytes());
        h.update((p.rejected.len as u64).to_le_bytes());
    }
    hex::encode(h.finalize())
}

/// [`train_dpo`] that saves its state after each epoch and can go on from one: a run resumed
/// after epoch k ends exactly (bit for bit) as the same run never stopped.
pub fn train_dpo_resumable(
    base_path: &Path,
    pairs: &[LoadedPair],
    c: &DpoConfig,
    threads: Option<usize>,
    resumable: Resumable<'_>,
    mut on_epoch: impl FnMut(&DpoEpoch) -> ControlFlow<()>,
) -> Result<(Policy, Vec<DpoEpoch>, usize), DpoError> {
    let Resumable { from, save, note } = resumable;
    c.validate().map_err(|e| DpoError::Setting(e.0))?;
    let base = Policy::load(base_path)?;
    // The trained network, a second copy of the base.
    let mut net = Policy::load(base_path)?;
    let recurrent = matches!(base, Policy::Gru(_));
    let (obs_dim, act_dim) = (base.config().obs_dim, base.config().act_dim);
    let dims = (obs_dim, act_dim, recurrent);
    let dev = Device::Cpu;
    let mut prepared = Vec::with_capacity(pairs.len());
    for p in pairs {
        if p.chosen.spec() != base.spec() {
            return Err(DpoError::Pair {
                pair: p.pair_id.clone(),
                problem: format!(
                    "trajectories of {}, the base policy is for {}",
                    p.chosen.env_id,
                    base.config().env_id
                ),
            });
        }
        let (cw, cl) = (
            rows(&p.chosen, p.segment, &p.pair_id, c)?,
            rows(&p.rejected, p.segment, &p.pair_id, c)?,
        );
        let mut ref_logp = [0f32; 2];
        let mut ref_mean = Vec::new();
        for (j, r) in [&cw, &cl].into_iter().enumerate() {
            let (logp, mean) = reference(&base, r, obs_dim, act_dim, &dev)?;
            ref_logp[j] = logp;
            ref_mean.extend(mean);
        }
        prepared.push(PreparedPair {
            id: p.pair_id.clone(),
            tie: p.tie,
            chosen: cw,
            rejected: cl,
            ref_logp,
            ref_mean,
        });
    }
    let mut rng = NpRandom::from_seed(c.seed);
    let mut order: Vec<usize> = (0..prepared.len()).collect();
    super::bc::shuffle(&mut order, &mut rng);
    let n_val =
        ((order.len() as f64 * c.val_frac).floor() as usize).min(order.len().saturating_sub(1));
    let (val_idx, train_idx) = order.split_at(n_val);
    let (val_idx, mut train_idx) = (val_idx.to_vec(), train_idx.to_vec());
    let base_log_std = base.log_std().detach();

    // The log-std stays the base's unless asked: the optimizer never sees it.
    let log_std_id = net.log_std().id();
    let trained: Vec<candle_core::Var> = net
        .vars()
        .into_iter()
        .filter(|v| c.train_log_std || v.as_tensor().id() != log_std_id)
        .collect();
    let mut opt = AdamW::new(
        trained.clone(),
        ParamsAdamW {
            lr: c.lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let mut history: Vec<DpoEpoch> = Vec::new();
    let mut best: Option<(f64, usize, Vec<Tensor>)> = None;
    let key = run_key(c, &prepared);
    let mut first = 0;
    if let Some(bytes) = from {
        match resume::DpoState::from_bytes(&bytes, &key) {
            Ok(st) if st.epoch < c.epochs && st.net.len() == net.vars().len() => {
                for (v, t) in net.vars().iter().zip(&st.net) {
                    v.set(t)?;
                }
                opt.restore(&st.opt)?;
                rng = NpRandom::from_words(st.rng);
                train_idx = st.train_idx;
                history = st.history;
                best = Some((st.best_score, st.best_epoch, st.best));
                first = st.epoch + 1;
                note(format!(
                    "resuming after epoch {} of {} from the saved state",
                    st.epoch, c.epochs
                ));
            }
            Ok(st) => note(format!(
                "the saved state (after epoch {} of {}) does not fit this run; starting over",
                st.epoch, c.epochs
            )),
            Err(e) => note(format!("the saved state is not used ({e}); starting over")),
        }
    }
    for epoch in first..=c.epochs {
        let train_loss = if epoch == 0 {
            measure(&net, &base_log_std, &prepared, &train_idx, c, dims)?.0
        } else {
            super::bc::shuffle(&mut train_idx, &mut rng);
            let (mut sum, mut n) = (0.0, 0usize);
            for chunk in train_idx.chunks(c.batch) {
                let ps: Vec<&PreparedPair> = chunk.iter().map(|&i| &prepared[i]).collect();
                let b = batch(&ps, obs_dim, act_dim, recurrent, &dev)?;
                let (_, l) = loss(&net, &base_log_std, &b, c)?;
                match c.max_grad_norm {
                    None => opt.backward_step(&l)?,
                    Some(max) => {
                        let grads = clip_grad_norm(l.backward()?, &trained, max)?;
                        opt.step(&grads)?
                    }
                }
                sum += l.to_scalar::<f32>()? as f64 * ps.len() as f64;
                n += ps.len();
            }
            sum / n.max(1) as f64
        };
        let (mut val_loss, mut val_acc, mut val_margin) = (None, None, None);
        if !val_idx.is_empty() {
            let (l, a, m) = measure(&net, &base_log_std, &prepared, &val_idx, c, dims)?;
            (val_loss, val_acc, val_margin) = (Some(l), a, Some(m));
        }
        let eval = if c.eval_episodes > 0 {
            Some(evaluate_net(
                &net,
                Path::new("dpo"),
                &EvalConfig {
                    threads,
                    ..EvalConfig::greedy(c.eval_episodes, c.eval_seed)
                },
            )?)
        } else {
            None
        };
        // The kept epoch: the highest evaluation return on the selection seeds (epoch 0, the
        // base, included), or with no evaluation the last epoch.
        let score = match &eval {
            Some(e) => e.mean_return,
            None => epoch as f64,
        };
        if best.as_ref().is_none_or(|(s, _, _)| score > *s) {
            let snapshot = net
                .vars()
                .iter()
                .map(|v| v.as_tensor().copy())
                .collect::<Result<Vec<_>, _>>()?;
            best = Some((score, epoch, snapshot));
        }
        let stats = DpoEpoch {
            epoch,
            train_loss,
            val_loss,
            val_accuracy: val_acc,
            val_margin,
            eval,
        };
        let go_on = on_epoch(&stats);
        history.push(stats);
        if go_on.is_break() {
            return Err(DpoError::Cancelled);
        }
        if epoch < c.epochs {
            let (best_score, best_epoch, best_w) = best.as_ref().expect("set above");
            let st = resume::DpoState {
                key: key.clone(),
                epoch,
                rng: rng.to_words(),
                train_idx: train_idx.clone(),
                history: history.clone(),
                best_score: *best_score,
                best_epoch: *best_epoch,
                best: best_w.clone(),
                net: net
                    .vars()
                    .iter()
                    .map(|v| v.as_tensor().copy())
                    .collect::<Result<Vec<_>, _>>()?,
                opt: opt.state()?,
            };
            st.to_bytes().and_then(|b| save(&b)).map_err(|e| {
                DpoError::Save(format!("saving the state after epoch {epoch}: {e}"))
            })?;
        }
    }
    let (_, best_epoch, weights) = best.expect("at least epoch 0");
    for (v, w) in net.vars().iter().zip(&weights) {
        v.set(w)?;
    }
    net.config_mut().provenance = serde_json::json!({
        "trained_by": "pairlab train dpo",
        "base": base_path.display().to_string(),
        "dpo": c,
        "pairs": pairs.len(),
        "val_pairs": val_idx.len(),
        "best_epoch": best_epoch,
        "first_pair": prepared.first().map(|p| p.id.clone()),
    });
    Ok((net, history, best_epoch))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::gru::GaussianGru;
    use crate::policy::{GaussianMlp, GaussianPolicy};
    use crate::sim::{EnvId, EnvSpec};

    #[test]
    fn a_config_names_each_bad_setting_once() {
        assert!(DpoConfig::default().validate().is_ok());
        assert!(DpoConfig::paper().validate().is_ok());
        let bad = |c: DpoConfig| c.validate().unwrap_err().0;
        let d = DpoConfig::default;
        assert_eq!(
            bad(DpoConfig { batch: 0, ..d() }),
            "epochs and batch must be at least 1"
        );
        assert_eq!(
            bad(DpoConfig { lr: 0.0, ..d() }),
            "beta and lr must be > 0 (beta 1, lr 0)"
        );
        assert_eq!(
            bad(DpoConfig {
                lambda: -1.0,
                ..d()
            }),
            "lambda must be >= 0, got -1"
        );
        assert_eq!(
            bad(DpoConfig {
                val_frac: 1.0,
                ..d()
            }),
            "val_frac must be in [0, 1), got 1"
        );
        assert_eq!(
            bad(DpoConfig {
                max_grad_norm: Some(0.0),
                ..d()
            }),
            "max_grad_norm must be > 0, got 0"
        );
    }

    #[test]
    fn clipping_scales_a_large_gradient_to_the_norm_and_leaves_a_small_one() {
        let dev = Device::Cpu;
        let a = candle_core::Var::from_slice(&[3f32, 0.0], 2, &dev).unwrap();
        let b = candle_core::Var::from_slice(&[0f32, 4.0], 2, &dev).unwrap();
        let vars = [a.clone(), b.clone()];
        // d/dx of sum(x^2 / 2) is x: the gradients are (3, 0) and (0, 4), global norm 5.
        let grads = || {
            let l = ((a.as_tensor().sqr().unwrap().sum_all().unwrap()
                + b.as_tensor().sqr().unwrap().sum_all().unwrap())
            .unwrap()
                * 0.5)
                .unwrap();
            l.backward().unwrap()
        };
        let get = |g: &candle_core::backprop::GradStore, v: &candle_core::Var| {
            g.get(v.as_tensor()).unwrap().to_vec1::<f32>().unwrap()
        };
        let g = clip_grad_norm(grads(), &vars, 1.0).unwrap();
        let (ga, gb) = (get(&g, &a), get(&g, &b));
        assert!(
            (ga[0] - 0.6).abs() < 1e-5 && (gb[1] - 0.8).abs() < 1e-5,
            "{ga:?} {gb:?}"
        );
        let g = clip_grad_norm(grads(), &vars, 10.0).unwrap();
        assert_eq!((get(&g, &a), get(&g, &b)), (vec![3.0, 0.0], vec![0.0, 4.0]));
    }

    /// The defaults with summed log-likelihoods: the hand computations below sum.
    fn summed() -> DpoConfig {
        DpoConfig {
            length_norm: false,
            ..DpoConfig::default()
        }
    }

    #[test]
    fn log_sigmoid_is_exact_and_stable() {
        let x = Tensor::new(
            &[-1000f32, -20.0, -1.0, 0.0, 1.0, 20.0, 1000.0],
            &Device::Cpu,
        )
        .unwrap();
        let y: Vec<f32> = log_sigmoid(&x).unwrap().to_vec1().unwrap();
        let want = [
            -1000.0f64,
            -20.000000002,
            -1.3132616875,
            -std::f64::consts::LN_2,
            -0.3132616875,
            -2.061e-9,
            0.0,
        ];
        for (a, b) in y.iter().zip(want) {
            assert!(
                (*a as f64 - b).abs() < 1e-5 * b.abs().max(1.0),
                "{a} vs {b}"
            );
            assert!(a.is_finite());
        }
    }

    /// A 2-step Pusher trajectory with given actions (observations made up, fixed).
    fn traj(seed: u64, scale: f32) -> Trajectory {
        traj_of(seed, scale, 2)
    }

    fn traj_of(seed: u64, scale: f32, steps: usize) -> Trajectory {
        let mut rng = NpRandom::from_seed(seed);
        let obs: Vec<Vec<f64>> = (0..=steps)
            .map(|_| rng.uniform_vec(-1.0, 1.0, 23))
            .collect();
        let acts: Vec<Vec<f32>> = (0..steps)
            .map(|_| {
                (0..7)
                    .map(|_| rng.uniform(-1.0, 1.0) as f32 * scale)
                    .collect()
            })
            .collect();
        Trajectory {
            env_id: EnvId::PusherV5,
            obs_layout: None,
            seed: 0,
            policy: "test".into(),
            policy_seed: None,
            temperature: None,
            qpos0: vec![0.0; 11],
            qvel0: vec![0.0; 11],
            observations: obs,
            actions: Actions::Box(acts),
            rewards: vec![0.0; steps],
            reward_terms: Default::default(),
            terminated: false,
            truncated: false,
            noise_window: None,
            noise_cost: None,
            qpos: vec![vec![0.0; 11]; steps + 1],
            qvel: vec![vec![0.0; 11]; steps + 1],
        }
    }

    fn traj_logp(net: &GaussianMlp, t: &Trajectory) -> f64 {
        let r = rows(t, None, "x", &summed()).unwrap();
        let o = Tensor::from_vec(r.obs, (r.len, 23), &Device::Cpu).unwrap();
        let a = Tensor::from_vec(r.act, (r.len, 7), &Device::Cpu).unwrap();
        net.log_prob(&o, &a)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|x| *x as f64)
            .sum()
    }

    #[test]
    fn losses_match_hand_computed_values_for_every_variant() {
        let dir = tempfile::tempdir().unwrap();
        let base = GaussianMlp::new(EnvSpec::new(EnvId::PusherV5), &[8], -0.3, 2).unwrap();
        base.save(dir.path()).unwrap();
        // The trained policy differs from the base: perturb its weights.
        let policy =
            Policy::Mlp(GaussianMlp::new(EnvSpec::new(EnvId::PusherV5), &[8], -0.1, 3).unwrap());
        let Policy::Mlp(net) = &policy else {
            unreachable!()
        };
        let pairs = [
            (traj(1, 0.5), traj(2, 1.5), false),
            (traj(3, 1.0), traj(4, 0.2), true),
        ];
        let prepared: Vec<PreparedPair> = pairs
            .iter()
            .enumerate()
            .map(|(k, (w, l, tie))| {
                let (cw, cl) = (
                    rows(w, None, "p", &summed()).unwrap(),
                    rows(l, None, "p", &summed()).unwrap(),
                );
                let mut ref_mean = Vec::new();
                for r in [&cw, &cl] {
                    let o = Tensor::from_vec(r.obs.clone(), (r.len, 23), &Device::Cpu).unwrap();
                    ref_mean.extend(
                        base.mean(&o)
                            .unwrap()
                            .flatten_all()
                            .unwrap()
                            .to_vec1::<f32>()
                            .unwrap(),
                    );
                }
                PreparedPair {
                    id: k.to_string(),
                    tie: *tie,
                    chosen: cw,
                    rejected: cl,
                    ref_logp: [traj_logp(&base, w) as f32, traj_logp(&base, l) as f32],
                    ref_mean,
                }
            })
            .collect();
        let refs: Vec<&PreparedPair> = prepared.iter().collect();
        let b = batch(&refs, 23, 7, false, &Device::Cpu).unwrap();
        let ls = |x: f64| -((-x).max(0.0) + (-x.abs()).exp().ln_1p());
        let beta = 0.2;
        for variant in [Variant::Ref, Variant::RefFree, Variant::Regularized] {
            let c = DpoConfig {
                variant,
                beta,
                lambda: 0.7,
                ..summed()
            };
            let (delta, l) = loss(&policy, &base.log_std().detach(), &b, &c).unwrap();
            let delta: Vec<f32> = delta.to_vec1().unwrap();
            let mut want = 0.0;
            for (k, (w, lo, tie)) in pairs.iter().enumerate() {
                let m = match variant {
                    Variant::Ref => {
                        (traj_logp(net, w) - traj_logp(&base, w))
                            - (traj_logp(net, lo) - traj_logp(&base, lo))
                    }
                    _ => traj_logp(net, w) - traj_logp(net, lo),
                };
                assert!(
                    (delta[k] as f64 - beta * m).abs() < 1e-3,
                    "{variant:?} pair {k}: {} vs {}",
                    delta[k],
                    beta * m
                );
                want += if *tie {
                    -0.5 * ls(beta * m) - 0.5 * ls(-beta * m)
                } else {
                    -ls(beta * m)
                };
            }
            want /= 2.0;
            if variant == Variant::Regularized {
                // Closed-form KL of diagonal Gaussians, summed over each trajectory's 2 states,
                // averaged over the 4 trajectories, on the margin's scale (times beta).
                let (s_b, s) = ((-0.3f64).exp(), (-0.1f64).exp());
                let mut kl = 0.0;
                for (w, lo, _) in &pairs {
                    for t in [w, lo] {
                        let r = rows(t, None, "x", &summed()).unwrap();
                        let o = Tensor::from_vec(r.obs, (r.len, 23), &Device::Cpu).unwrap();
                        let mb: Vec<Vec<f32>> = base.mean(&o).unwrap().to_vec2().unwrap();
                        let mn: Vec<Vec<f32>> = net.mean(&o).unwrap().to_vec2().unwrap();
                        for (x, y) in mb.iter().zip(&mn) {
                            kl += x
                                .iter()
                                .zip(y)
                                .map(|(a, b)| {
                                    (s / s_b).ln()
                                        + (s_b * s_b + ((a - b) as f64).powi(2)) / (2.0 * s * s)
                                        - 0.5
                                })
                                .sum::<f64>();
                        }
                    }
                }
                want += 0.7 * beta * kl / 4.0;
            }
            let got = l.to_scalar::<f32>().unwrap() as f64;
            assert!(
                (got - want).abs() < 1e-4 * want.abs().max(1.0),
                "{variant:?}: {got} vs {want}"
            );
        }
    }

    /// Means of a GRU acting step by step through a whole trajectory (its own hidden state
    /// carried from reset), the reference every batched forward must equal.
    fn stepped_means(net: &GaussianGru, t: &Trajectory) -> Vec<Vec<f32>> {
        let mut h = vec![0f32; net.hidden()];
        let mut rng = NpRandom::from_seed(0);
        t.observations[..t.len()]
            .iter()
            .map(|o| net.act(o, &mut h, 1.0, true, &mut rng).unwrap())
            .collect()
    }

    fn stepped_logp(net: &GaussianGru, t: &Trajectory) -> f64 {
        let ls: Vec<f32> = net.log_std().to_vec1().unwrap();
        let Actions::Box(acts) = &t.actions else {
            panic!()
        };
        stepped_means(net, t)
            .iter()
            .zip(acts)
            .map(|(m, a)| {
                m.iter()
                    .zip(a)
                    .zip(&ls)
                    .map(|((m, a), l)| {
                        let (m, a, l) = (*m as f64, *a as f64, *l as f64);
                        -0.5 * ((a - m) / l.exp()).powi(2)
                            - l
                            - 0.5 * (2.0 * std::f64::consts::PI).ln()
                    })
                    .sum::<f64>()
            })
            .sum()
    }

    #[test]
    fn gru_losses_over_whole_trajectories_of_different_lengths_match_stepping() {
        let dir = tempfile::tempdir().unwrap();
        let spec = EnvSpec::new(EnvId::PusherV5);
        GaussianGru::new(spec, 6, -0.3, 2)
            .unwrap()
            .save(dir.path())
            .unwrap();
        let base = Policy::load(dir.path()).unwrap();
        let Policy::Gru(base_gru) = &base else {
            panic!("a GRU checkpoint loads as a GRU")
        };
        let policy = Policy::Gru(GaussianGru::new(spec, 6, -0.1, 3).unwrap());
        let Policy::Gru(net) = &policy else {
            unreachable!()
        };
        // Lengths 5/3 and 2/6: padding on either side, and to the batch's longest (6).
        let pairs = [
            (traj_of(1, 0.5, 5), traj_of(2, 1.5, 3), false),
            (traj_of(3, 1.0, 2), traj_of(4, 0.2, 6), true),
        ];
        let prepared: Vec<PreparedPair> = pairs
            .iter()
            .enumerate()
            .map(|(k, (w, l, tie))| {
                let (cw, cl) = (
                    rows(w, None, "p", &summed()).unwrap(),
                    rows(l, None, "p", &summed()).unwrap(),
                );
                let (lw, mw) = reference(&base, &cw, 23, 7, &Device::Cpu).unwrap();
                let (ll, ml) = reference(&base, &cl, 23, 7, &Device::Cpu).unwrap();
                assert!((lw as f64 - stepped_logp(base_gru, w)).abs() < 1e-3);
                assert!((ll as f64 - stepped_logp(base_gru, l)).abs() < 1e-3);
                PreparedPair {
                    id: k.to_string(),
                    tie: *tie,
                    chosen: cw,
                    rejected: cl,
                    ref_logp: [lw, ll],
                    ref_mean: [mw, ml].concat(),
                }
            })
            .collect();
        let refs: Vec<&PreparedPair> = prepared.iter().collect();
        let b = batch(&refs, 23, 7, true, &Device::Cpu).unwrap();
        assert_eq!(b.obs.dims(), [4, 6, 23]);
        let ls = |x: f64| -((-x).max(0.0) + (-x.abs()).exp().ln_1p());
        let beta = 0.2;
        for variant in [Variant::Ref, Variant::RefFree, Variant::Regularized] {
            let c = DpoConfig {
                variant,
                beta,
                lambda: 0.7,
                ..summed()
            };
            let (delta, l) = loss(&policy, &base.log_std().detach(), &b, &c).unwrap();
            let delta: Vec<f32> = delta.to_vec1().unwrap();
            let mut want = 0.0;
            for (k, (w, lo, tie)) in pairs.iter().enumerate() {
                let m = match variant {
                    Variant::Ref => {
                        (stepped_logp(net, w) - stepped_logp(base_gru, w))
                            - (stepped_logp(net, lo) - stepped_logp(base_gru, lo))
                    }
                    _ => stepped_logp(net, w) - stepped_logp(net, lo),
                };
                assert!(
                    (delta[k] as f64 - beta * m).abs() < 1e-3,
                    "{variant:?} pair {k}: {} vs {}",
                    delta[k],
                    beta * m
                );
                want += if *tie {
                    -0.5 * ls(beta * m) - 0.5 * ls(-beta * m)
                } else {
                    -ls(beta * m)
                };
            }
            want /= 2.0;
            if variant == Variant::Regularized {
                // Summed over each trajectory's real states (the padding counts for nothing),
                // averaged over the 4 trajectories, times beta.
                let (s_b, s) = ((-0.3f64).exp(), (-0.1f64).exp());
                let mut kl = 0.0;
                for (w, lo, _) in &pairs {
                    for t in [w, lo] {
                        let (mb, mn) = (stepped_means(base_gru, t), stepped_means(net, t));
                        for (x, y) in mb.iter().zip(&mn) {
                            kl += x
                                .iter()
                                .zip(y)
                                .map(|(a, b)| {
                                    (s / s_b).ln()
                                        + (s_b * s_b + ((a - b) as f64).powi(2)) / (2.0 * s * s)
                                        - 0.5
                                })
                                .sum::<f64>();
                        }
                    }
                }
                want += 0.7 * beta * kl / 4.0;
            }
            let got = l.to_scalar::<f32>().unwrap() as f64;
            assert!(
                (got - want).abs() < 1e-4 * want.abs().max(1.0),
                "{variant:?}: {got} vs {want}"
            );
        }
    }

    /// Mean over the pairs' states of KL(base ‖ net) for two MLPs with the same log-std.
    fn mean_kl(base: &GaussianMlp, net: &GaussianMlp, pairs: &[LoadedPair]) -> f64 {
        let var: Vec<f32> = base
            .log_std()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|l| (2.0 * l).exp())
            .collect();
        let (mut kl, mut n) = (0.0, 0usize);
        for p in pairs {
            for t in [&p.chosen, &p.rejected] {
                let r = rows(t, None, "x", &summed()).unwrap();
                let o = Tensor::from_vec(r.obs, (r.len, 23), &Device::Cpu).unwrap();
                let mb: Vec<Vec<f32>> = base.mean(&o).unwrap().to_vec2().unwrap();
                let mn: Vec<Vec<f32>> = net.mean(&o).unwrap().to_vec2().unwrap();
                for (x, y) in mb.iter().zip(&mn) {
                    kl += x
                        .iter()
                        .zip(y)
                        .zip(&var)
                        .map(|((a, b), v)| ((a - b) as f64).powi(2) / (2.0 * *v as f64))
                        .sum::<f64>();
                    n += 1;
                }
            }
        }
        kl / n as f64
    }

    #[test]
    fn the_kl_weight_acts_on_the_margins_scale_and_log_std_stays_frozen() {
        let dir = tempfile::tempdir().unwrap();
        let base = GaussianMlp::new(EnvSpec::new(EnvId::PusherV5), &[16], -0.5, 7).unwrap();
        base.save(dir.path()).unwrap();
        let pairs: Vec<LoadedPair> = (0..8)
            .map(|k| LoadedPair {
                pair_id: k.to_string(),
                tie: false,
                chosen: traj_of(100 + k, 1.0, 20),
                rejected: traj_of(200 + k, 1.0, 20),
                segment: None,
            })
            .collect();
        let run = |lambda: f64, train_log_std: bool| {
            let c = DpoConfig {
                variant: Variant::Regularized,
                beta: 0.1,
                lr: 3e-3,
                epochs: 4,
                lambda,
                train_log_std,
                batch: 1,
                val_frac: 0.0,
                eval_episodes: 0,
                ..summed()
            };
            let (net, _, best) = train_dpo(dir.path(), &pairs, &c, Some(1), |_| {
                ControlFlow::Continue(())
            })
            .unwrap();
            assert_eq!(best, 4, "no evaluation: the last epoch");
            let Policy::Mlp(net) = net else { panic!() };
            net
        };
        let free = run(0.0, false);
        let (tiny, one) = (run(0.01, false), run(1.0, false));
        let (k_free, k_tiny, k_one) = (
            mean_kl(&base, &free, &pairs),
            mean_kl(&base, &tiny, &pairs),
            mean_kl(&base, &one, &pairs),
        );
        eprintln!("KL per state: lambda 0 {k_free:.5}, 0.01 {k_tiny:.5}, 1 {k_one:.5}");
        // λ = 0.01 barely holds the policy; λ = 1 (a nat of KL for a nat of margin) does.
        assert!(k_tiny > 0.7 * k_free, "{k_tiny} vs {k_free}");
        assert!(k_one < 0.4 * k_free, "{k_one} vs {k_free}");
        // The log-std is the base's unless asked for.
        let ls = |n: &GaussianMlp| n.log_std().to_vec1::<f32>().unwrap();
        assert_eq!(ls(&free), ls(&base));
        assert_ne!(ls(&run(0.0, true)), ls(&base));
    }

    #[test]
    fn a_run_resumed_after_an_epoch_ends_bit_for_bit_as_one_never_stopped() {
        let dir = tempfile::tempdir().unwrap();
        let base = GaussianMlp::new(EnvSpec::new(EnvId::PusherV5), &[16], -0.5, 7).unwrap();
        base.save(dir.path()).unwrap();
        let pairs: Vec<LoadedPair> = (0..8)
            .map(|k| LoadedPair {
                pair_id: k.to_string(),
                tie: k == 3,
                chosen: traj_of(100 + k, 1.0, 20),
                rejected: traj_of(200 + k, 1.0, 20),
                segment: None,
            })
            .collect();
        let c = DpoConfig {
            beta: 0.1,
            lr: 3e-3,
            epochs: 4,
            batch: 2,
            val_frac: 0.25,
            eval_episodes: 2,
            ..summed()
        };
        let weights = |p: &Policy| -> Vec<Vec<u32>> {
            p.vars()
                .iter()
                .map(|v| {
                    v.as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                        .into_iter()
                        .map(f32::to_bits)
                        .collect()
                })
                .collect()
        };
        let run = |c: &DpoConfig, from: Option<Vec<u8>>| {
            let mut states = Vec::new();
            let mut notes = Vec::new();
            let mut save = |b: &[u8]| {
                states.push(b.to_vec());
                Ok(())
            };
            let mut note = |n: String| notes.push(n);
            let r = Resumable {
                from,
                save: &mut save,
                note: &mut note,
            };
            let mut seen = Vec::new();
            let (net, history, best) =
                train_dpo_resumable(dir.path(), &pairs, c, Some(1), r, |e| {
                    seen.push(e.epoch);
                    ControlFlow::Continue(())
                })
                .unwrap();
            (net, history, best, states, notes, seen)
        };
        let (net, history, best, states, notes, seen) = run(&c, None);
        assert!(notes.is_empty());
        assert_eq!(seen, vec![0, 1, 2, 3, 4]);
        assert_eq!(states.len(), 4, "a state after each epoch but the last");
        let json = |h: &[DpoEpoch]| serde_json::to_string(h).unwrap();
        for k in [0, 2] {
            let (again, h, b, _, notes, seen) = run(&c, Some(states[k].clone()));
            assert_eq!(
                notes,
                vec![format!(
                    "resuming after epoch {k} of 4 from the saved state"
                )]
            );
            assert_eq!(seen, ((k + 1)..=4).collect::<Vec<_>>());
            assert_eq!(weights(&again), weights(&net), "resumed after epoch {k}");
            assert_eq!((json(&h), b), (json(&history), best));
        }
        // A state of another run (another learning rate), or not a state at all, is not used.
        let other = DpoConfig {
            lr: 1e-3,
            ..c.clone()
        };
        let (_, _, _, _, notes, seen) = run(&other, Some(states[1].clone()));
        assert_eq!(seen, vec![0, 1, 2, 3, 4]);
        assert!(notes[0].contains("another run"), "{notes:?}");
        let (again, _, _, _, notes, _) = run(&c, Some(b"not a state".to_vec()));
        assert!(notes[0].contains("not a safetensors file"), "{notes:?}");
        assert_eq!(weights(&again), weights(&net));
    }

    #[test]
    fn a_branch_window_and_length_norm_set_the_step_weights() {
        let mut t = traj_of(9, 1.0, 4);
        t.noise_window = Some([1, 3]);
        let r = rows(&t, None, "w", &DpoConfig::default()).unwrap();
        // Per step: each counted step 1/2, and the KL's total weight 1 spread over 4 states.
        assert_eq!(r.lp_w, vec![0.0, 0.5, 0.5, 0.0]);
        assert_eq!(r.kl_w, 0.25);
        let r = rows(&t, None, "w", &summed()).unwrap();
        assert_eq!(r.lp_w, vec![0.0, 1.0, 1.0, 0.0]);
        assert_eq!(r.kl_w, 0.5);
        let all = DpoConfig {
            window_only: false,
            ..summed()
        };
        let r = rows(&t, None, "w", &all).unwrap();
        assert_eq!((r.lp_w, r.kl_w), (vec![1.0; 4], 1.0));
    }

    #[test]
    fn a_segment_counts_only_its_shown_steps() {
        let mut t = traj_of(9, 1.0, 6);
        let all = DpoConfig {
            window_only: false,
            ..summed()
        };
        // Steps [2, 5) shown: only they count, summed or length-normalised.
        let r = rows(&t, Some([2, 5]), "s", &all).unwrap();
        assert_eq!(r.lp_w, vec![0.0, 0.0, 1.0, 1.0, 1.0, 0.0]);
        assert_eq!(r.kl_w, 0.5);
        let r = rows(&t, Some([2, 5]), "s", &DpoConfig::default()).unwrap();
        let third = 1.0 / 3.0;
        assert_eq!(r.lp_w, vec![0.0, 0.0, third, third, third, 0.0]);
        // A window past a shorter trajectory's end counts what it has.
        let r = rows(&t, Some([4, 10]), "s", &all).unwrap();
        assert_eq!(r.lp_w, vec![0.0, 0.0, 0.0, 0.0, 1.0, 1.0]);
        // With a noise window too: the steps both hold; none when they do not meet.
        t.noise_window = Some([1, 3]);
        let r = rows(&t, Some([2, 5]), "s", &summed()).unwrap();
        assert_eq!(r.lp_w, vec![0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        let r = rows(&t, Some([4, 6]), "s", &summed()).unwrap();
        assert_eq!((r.lp_w, r.kl_w), (vec![0.0; 6], 0.0));
    }
}
