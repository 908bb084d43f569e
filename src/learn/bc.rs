//! Behaviour cloning of a Gaussian policy, an MLP (the paper's Pusher model) or a GRU (its
//! Humanoid model): negative log-likelihood of the demonstrated actions, over windows of
//! consecutive steps (the GRU first runs the `burn_in` steps before each window, uncounted, so
//! it starts the window from a hidden state like a rollout's there), with Adam and a held-out
//! validation split of episodes.
//!
//! Every hyperparameter is a field of [`BcConfig`] with the paper's Pusher default.

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use std::ops::ControlFlow;

use crate::data::trajectory::{Actions, Trajectory};
use crate::policy::gru::GaussianGru;
use crate::policy::{GaussianMlp, GaussianPolicy, ObsNorm, Policy, PolicyError};
use crate::sim::rng::NpRandom;

/// Smallest observation std used for normalisation (observations are in m, rad, m/s, rad/s).
const STD_FLOOR: f64 = 1e-2;

/// Behaviour cloning's settings: each default is in `impl Default` below; `train bc` and the
/// `train_bc` job take theirs from it.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, clap::Args)]
#[serde(default)]
pub struct BcConfig {
    /// Windows per batch (the paper: 64).
    #[arg(long, default_value_t = BcConfig::default().batch)]
    pub batch: usize,
    /// Steps per window (the paper: 32).
    #[arg(long, default_value_t = BcConfig::default().window)]
    pub window: usize,
    /// Adam learning rate (the paper: 3e-3 Pusher, 1e-3 Humanoid).
    #[arg(long, default_value_t = BcConfig::default().lr)]
    pub lr: f64,
    /// Passes over the training windows (the paper: 20 Pusher, 5 Humanoid).
    #[arg(long, default_value_t = BcConfig::default().epochs)]
    pub epochs: usize,
    /// Share of episodes held out for validation.
    #[arg(long, default_value_t = BcConfig::default().val_frac)]
    pub val_frac: f64,
    /// mlp (Gaussian MLP, the paper's Pusher model) or gru (Gaussian GRU, its Humanoid model).
    #[arg(long, default_value_t = BcConfig::default().arch)]
    pub arch: BcArch,
    /// Hidden layer widths of the MLP, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = BcConfig::default().hidden)]
    pub hidden: Vec<usize>,
    /// GRU units (the paper: 256).
    #[arg(long, default_value_t = BcConfig::default().gru_hidden)]
    pub gru_hidden: usize,
    /// GRU: steps before each window run through the GRU first, uncounted, so the window
    /// starts from a hidden state like the one a rollout carries there (at most the steps
    /// since the episode began; 0: every window starts from the zero state).
    #[arg(long, default_value_t = BcConfig::default().burn_in)]
    pub burn_in: usize,
    /// Initial log standard deviation of the policy.
    #[arg(long, default_value_t = BcConfig::default().log_std_init, allow_negative_numbers = true)]
    pub log_std_init: f32,
    /// Seeds the initial weights, the split and the batch order.
    #[arg(long, default_value_t = BcConfig::default().seed)]
    pub seed: u64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BcArch {
    #[default]
    Mlp,
    Gru,
}

crate::serde_names!(BcArch, "architecture");

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig {
            batch: 64,
            window: 32,
            lr: 3e-3,
            epochs: 20,
            val_frac: 0.1,
            arch: BcArch::Mlp,
            hidden: vec![256, 256],
            gru_hidden: 256,
            burn_in: 32,
            log_std_init: 0.0,
            seed: 0,
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct EpochStats {
    pub epoch: usize,
    /// Mean negative log-likelihood per step.
    pub train_nll: f64,
    pub val_nll: Option<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum BcError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("no demonstrations: the data holds no steps")]
    Empty,
    #[error("the demonstrations mix envs ({0} and {1}); train on one env at a time")]
    MixedEnvs(String, String),
    #[error("{0} has a discrete action space; behaviour cloning here needs Box actions")]
    Discrete(String),
    #[error("bad setting: {0}")]
    Setting(String),
    /// What the demonstrations make of the network is not a number: nothing is written.
    #[error("the demonstrations give a non-finite {0}; refusing to train (check the data's range)")]
    NotFinite(String),
    /// The callback asked to stop (a cancelled job).
    #[error("cancelled")]
    Cancelled,
}

/// Observations and actions of a set of episodes, as f32 rows.
struct Steps {
    obs: Vec<f32>,
    act: Vec<f32>,
    /// (first row, length) per episode.
    episodes: Vec<(usize, usize)>,
}

fn steps(trajs: &[&Trajectory]) -> Steps {
    let mut s = Steps {
        obs: Vec::new(),
        act: Vec::new(),
        episodes: Vec::new(),
    };
    let mut row = 0;
    for t in trajs {
        let Actions::Box(actions) = &t.actions else {
            unreachable!("checked by train_bc")
        };
        s.episodes.push((row, actions.len()));
        for (o, a) in t.observations.iter().zip(actions) {
            s.obs.extend(o.iter().map(|&x| x as f32));
            s.act.extend_from_slice(a);
            row += 1;
        }
    }
    s
}

/// A window of an episode: `len` counted steps from row `start`, after `burn` uncounted steps
/// (rows `start - burn..start`, all in the same episode).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Window {
    start: usize,
    len: usize,
    burn: usize,
}

/// Each episode cut into consecutive windows of `window` steps (the last one shorter), each
/// with up to `burn_in` steps before it.
fn windows(s: &Steps, window: usize, burn_in: usize) -> Vec<Window> {
    let mut w = Vec::new();
    for &(start, len) in &s.episodes {
        let mut k = 0;
        while k < len {
            w.push(Window {
                start: start + k,
                len: window.min(len - k),
                burn: burn_in.min(k),
            });
            k += window;
        }
    }
    w
}

fn batch_tensors(
    s: &Steps,
    wins: &[Window],
    obs_dim: usize,
    act_dim: usize,
    dev: &Device,
) -> Result<(Tensor, Tensor), candle_core::Error> {
    let rows: usize = wins.iter().map(|w| w.len).sum();
    let mut o = Vec::with_capacity(rows * obs_dim);
    let mut a = Vec::with_capacity(rows * act_dim);
    for &Window { start, len, .. } in wins {
        o.extend_from_slice(&s.obs[start * obs_dim..(start + len) * obs_dim]);
        a.extend_from_slice(&s.act[start * act_dim..(start + len) * act_dim]);
    }
    Ok((
        Tensor::from_vec(o, (rows, obs_dim), dev)?,
        Tensor::from_vec(a, (rows, act_dim), dev)?,
    ))
}

/// Windows with their burn-in, padded to `width` steps: `[B, width, obs]`, `[B, width, act]`
/// and a `[B, width]` mask that is 1 on counted steps (0 on burn-in and padding).
fn padded_tensors(
    s: &Steps,
    wins: &[Window],
    width: usize,
    obs_dim: usize,
    act_dim: usize,
    dev: &Device,
) -> Result<(Tensor, Tensor, Tensor), candle_core::Error> {
    let b = wins.len();
    let mut o = vec![0f32; b * width * obs_dim];
    let mut a = vec![0f32; b * width * act_dim];
    let mut m = vec![0f32; b * width];
    for (k, w) in wins.iter().enumerate() {
        let (first, n) = (w.start - w.burn, w.burn + w.len);
        o[k * width * obs_dim..(k * width + n) * obs_dim]
            .copy_from_slice(&s.obs[first * obs_dim..(first + n) * obs_dim]);
        a[k * width * act_dim..(k * width + n) * act_dim]
            .copy_from_slice(&s.act[first * act_dim..(first + n) * act_dim]);
        m[k * width + w.burn..k * width + n].fill(1.0);
    }
    Ok((
        Tensor::from_vec(o, (b, width, obs_dim), dev)?,
        Tensor::from_vec(a, (b, width, act_dim), dev)?,
        Tensor::from_vec(m, (b, width), dev)?,
    ))
}

/// Fisher-Yates with pairlab's generator.
pub(crate) fn shuffle<T>(v: &mut [T], rng: &mut NpRandom) {
    for i in (1..v.len()).rev() {
        let j = ((rng.next_f64() * (i + 1) as f64) as usize).min(i);
        v.swap(i, j);
    }
}

/// Trains a Gaussian MLP or GRU (`config.arch`) on `demos`; `on_epoch` sees each epoch's
/// statistics as it ends.
pub fn train_bc(
    demos: &[Trajectory],
    config: &BcConfig,
    mut on_epoch: impl FnMut(&EpochStats) -> ControlFlow<()>,
) -> Result<(Policy, Vec<EpochStats>), BcError> {
    if config.batch == 0 || config.window == 0 || config.epochs == 0 {
        return Err(BcError::Setting(
            "batch, window and epochs must be at least 1".into(),
        ));
    }
    if !(config.lr.is_finite() && config.lr > 0.0) {
        return Err(BcError::Setting(format!(
            "lr must be > 0, got {}",
            config.lr
        )));
    }
    if !(0.0..1.0).contains(&config.val_frac) {
        return Err(BcError::Setting(format!(
            "val_frac must be in [0, 1), got {}",
            config.val_frac
        )));
    }
    let first = demos.iter().find(|t| !t.is_empty()).ok_or(BcError::Empty)?;
    let spec = first.spec();
    if let Some(t) = demos.iter().find(|t| t.spec() != spec) {
        return Err(BcError::MixedEnvs(
            spec.id.to_string(),
            t.env_id.to_string(),
        ));
    }
    if matches!(first.actions, Actions::Discrete(_)) {
        return Err(BcError::Discrete(spec.id.to_string()));
    }
    let mut rng = NpRandom::from_seed(config.seed);
    let mut order: Vec<&Trajectory> = demos.iter().filter(|t| !t.is_empty()).collect();
    shuffle(&mut order, &mut rng);
    let n_val = ((order.len() as f64) * config.val_frac).floor() as usize;
    let n_val = n_val.min(order.len().saturating_sub(1));
    let (val, train) = order.split_at(n_val);
    let (train, val) = (steps(train), steps(val));

    // The sizes of the data: a registered model's observations are whatever its trajectories
    // hold (a native env's are checked against the env when the trajectories are read).
    let d = first.dims().map_err(|e| BcError::Setting(e.to_string()))?;
    let sizes = (d.obs, d.action.unwrap_or(1));
    let mut net = match config.arch {
        BcArch::Mlp => Policy::Mlp(GaussianMlp::new_sized(
            spec,
            sizes,
            &config.hidden,
            config.log_std_init,
            config.seed,
        )?),
        BcArch::Gru => Policy::Gru(GaussianGru::new_sized(
            spec,
            sizes,
            config.gru_hidden,
            config.log_std_init,
            config.seed,
        )?),
    };
    let (obs_dim, act_dim) = (net.config().obs_dim, net.config().act_dim);
    // Observation normalisation from the training split; stds are floored at STD_FLOOR so that
    // a dimension the demonstrations hardly moved is not magnified (then clipped) later.
    let rows = train.obs.len() / obs_dim;
    let mut mean = vec![0f64; obs_dim];
    let mut var = vec![0f64; obs_dim];
    for r in train.obs.chunks(obs_dim) {
        for (m, x) in mean.iter_mut().zip(r) {
            *m += *x as f64 / rows as f64;
        }
    }
    for r in train.obs.chunks(obs_dim) {
        for ((v, x), m) in var.iter_mut().zip(r).zip(&mean) {
            *v += (*x as f64 - m).powi(2) / rows as f64;
        }
    }
    let norm = ObsNorm {
        mean: mean.iter().map(|&m| m as f32).collect(),
        std: var
            .iter()
            .map(|&v| v.sqrt().max(STD_FLOOR) as f32)
            .collect(),
        clip: 10.0,
    };
    // The statistics, as the f32 the network holds: a value the data's check let through
    // must still not become a NaN or infinite weight.
    for (what, v) in [("mean", &norm.mean), ("std", &norm.std)] {
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(BcError::NotFinite(format!(
                "observation {what} (dimension {i}: {})",
                v[i]
            )));
        }
    }
    let finite_loss = |what: &str, epoch: usize, loss: f32| {
        if loss.is_finite() {
            Ok(loss)
        } else {
            Err(BcError::NotFinite(format!(
                "{what} ({loss} in epoch {epoch})"
            )))
        }
    };
    let vars = match &mut net {
        Policy::Mlp(p) => {
            p.set_obs_norm(norm)?;
            p.vars()
        }
        Policy::Gru(p) => {
            p.set_obs_norm(norm)?;
            p.vars()
        }
    };
    let dev = Device::Cpu;
    // Mean NLL per counted step over a set of windows (the GRU sees the burn-in, then
    // o_1..t within the window).
    let burn_in = match config.arch {
        BcArch::Mlp => 0,
        BcArch::Gru => config.burn_in,
    };
    let nll = |s: &Steps, wins: &[Window]| -> Result<Tensor, BcError> {
        Ok(match &net {
            Policy::Mlp(p) => {
                let (o, a) = batch_tensors(s, wins, obs_dim, act_dim, &dev)?;
                p.log_prob(&o, &a)?.mean_all()?.neg()?
            }
            Policy::Gru(p) => {
                let width = wins.iter().map(|w| w.burn + w.len).max().unwrap_or(0);
                let (o, a, m) = padded_tensors(s, wins, width, obs_dim, act_dim, &dev)?;
                let lp = p.log_prob(&o, &a)?;
                ((lp * &m)?.sum_all()? / m.sum_all()?.to_scalar::<f32>()? as f64)?.neg()?
            }
        })
    };
    let weights = vars.clone();
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr: config.lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let mut train_windows = windows(&train, config.window, burn_in);
    let val_windows = windows(&val, config.window, burn_in);
    let mut history = Vec::new();
    for epoch in 1..=config.epochs {
        shuffle(&mut train_windows, &mut rng);
        let (mut sum, mut n) = (0.0, 0usize);
        for chunk in train_windows.chunks(config.batch) {
            let loss = nll(&train, chunk)?;
            // Checked before the step: a non-finite loss would make every weight NaN.
            let l = finite_loss("training loss", epoch, loss.to_scalar::<f32>()?)?;
            opt.backward_step(&loss)?;
            let rows: usize = chunk.iter().map(|w| w.len).sum();
            sum += l as f64 * rows as f64;
            n += rows;
        }
        let val_nll = if val_windows.is_empty() {
            None
        } else {
            Some(finite_loss(
                "validation loss",
                epoch,
                nll(&val, &val_windows)?.to_scalar::<f32>()?,
            )? as f64)
        };
        let stats = EpochStats {
            epoch,
            train_nll: sum / n as f64,
            val_nll,
        };
        let go_on = on_epoch(&stats);
        history.push(stats);
        if go_on.is_break() {
            return Err(BcError::Cancelled);
        }
    }
    // The last step's weights (a finite loss can still give an overflowing gradient).
    for w in &weights {
        let v = w.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        if let Some(x) = v.iter().find(|x| !x.is_finite()) {
            return Err(BcError::NotFinite(format!("weight ({x} after training)")));
        }
    }
    let provenance = serde_json::json!({
        "trained_by": "pairlab train bc",
        "bc": config,
        "episodes": demos.len(),
        "train_episodes": train.episodes.len(),
        "val_episodes": val.episodes.len(),
        "final": history.last(),
    });
    match &mut net {
        Policy::Mlp(p) => p.config.provenance = provenance,
        Policy::Gru(p) => p.config.provenance = provenance,
    }
    Ok((net, history))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 31: demonstrations the network cannot hold (observations beyond f32, here built
    /// in memory past the file check; actions whose squared error overflows f32) are refused,
    /// not trained into NaN weights.
    #[test]
    fn non_finite_statistics_and_losses_are_refused() {
        use crate::sim::EnvId;
        let demo = |obs: f64, act: f32| Trajectory {
            env_id: EnvId::PusherV5,
            obs_layout: None,
            seed: 0,
            policy: "zero".into(),
            policy_seed: None,
            temperature: None,
            qpos0: vec![0.0; 11],
            qvel0: vec![0.0; 11],
            observations: vec![vec![obs; 23]; 3],
            actions: Actions::Box(vec![vec![act; 7]; 2]),
            rewards: vec![0.0; 2],
            reward_terms: Default::default(),
            terminated: false,
            truncated: false,
            qpos: vec![vec![0.0; 11]; 3],
            qvel: vec![vec![0.0; 11]; 3],
            noise_window: None,
            noise_cost: None,
        };
        let config = BcConfig {
            epochs: 2,
            hidden: vec![8],
            val_frac: 0.0,
            ..BcConfig::default()
        };
        let train = |demos: &[Trajectory]| {
            train_bc(demos, &config, |_| ControlFlow::Continue(()))
                .map(|_| ())
                .map_err(|e| e.to_string())
        };
        train(&[demo(0.5, 0.1), demo(-0.5, -0.1)]).unwrap();
        let e = train(&[demo(1e39, 0.1), demo(0.0, 0.1)]).unwrap_err();
        assert!(
            e.contains("non-finite observation mean (dimension 0: inf)"),
            "{e}"
        );
        let e = train(&[demo(0.0, 3e38), demo(0.0, -3e38)]).unwrap_err();
        assert!(e.contains("non-finite training loss"), "{e}");
    }

    #[test]
    fn windows_burn_in_only_steps_of_their_own_episode() {
        let s = Steps {
            obs: Vec::new(),
            act: Vec::new(),
            episodes: vec![(0, 70), (70, 10)],
        };
        let w = windows(&s, 32, 40);
        let got: Vec<(usize, usize, usize)> = w.iter().map(|w| (w.start, w.len, w.burn)).collect();
        // Episode 1: windows at 0, 32, 64 (burn-in clamped at its start); episode 2 starts
        // fresh at row 70.
        assert_eq!(
            got,
            vec![(0, 32, 0), (32, 32, 32), (64, 6, 40), (70, 10, 0)]
        );
        assert!(windows(&s, 32, 0).iter().all(|w| w.burn == 0));
    }
}
