//! PPO with Stable-Baselines3's defaults, read top to bottom in one file (as cleanrl does).
//!
//! Separate 64-64 tanh actor and critic; a Gaussian head with a state-independent log-std for
//! Box actions (actions clipped to the bounds when stepping, the unclipped sample kept for the
//! log-probability), a categorical head for Discrete; orthogonal initialisation (gain √2 hidden,
//! 0.01 policy head, 1 value head); GAE; per-minibatch advantage normalisation; the clipped
//! surrogate; value loss `mse(returns, values)`; global gradient-norm clipping; Adam (eps 1e-5);
//! and a time-limit truncation bootstrapped as SB3 does: `r += γ V(final observation)`.
//!
//! The actor is a policy checkpoint either way: a tanh [`GaussianMlp`] for Box actions, a tanh
//! [`CategoricalMlp`] for Discrete ones.

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use std::ops::ControlFlow;

use crate::policy::categorical::sample;
use crate::policy::checkpoint::varmap_of;
use crate::policy::mlp::Mlp;
use crate::policy::{
    Activation, AnyPolicy, CategoricalMlp, GaussianMlp, GaussianPolicy, Policy, PolicyError,
};
use crate::sim::rng::NpRandom;
use crate::sim::{Action, ActionSpace, Env, EnvSpec, SimError};

/// PPO's settings, Stable-Baselines3's defaults (the paper's baseline): each default is in
/// `impl Default` below; `train ppo` and the `train_ppo` job take theirs from it.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, clap::Args)]
#[serde(default)]
pub struct PpoConfig {
    /// Environment steps in total (over all envs).
    #[arg(long, default_value_t = PpoConfig::default().steps)]
    pub steps: usize,
    /// Envs stepped side by side.
    #[arg(long, default_value_t = PpoConfig::default().n_envs)]
    pub n_envs: usize,
    /// Steps per env per update (rollout length).
    #[arg(long, default_value_t = PpoConfig::default().n_steps)]
    pub n_steps: usize,
    /// Minibatch size.
    #[arg(long, default_value_t = PpoConfig::default().batch)]
    pub batch: usize,
    /// Passes over each rollout.
    #[arg(long, default_value_t = PpoConfig::default().epochs)]
    pub epochs: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = PpoConfig::default().lr)]
    pub lr: f64,
    /// Discount.
    #[arg(long, default_value_t = PpoConfig::default().gamma)]
    pub gamma: f64,
    /// GAE's λ.
    #[arg(long, default_value_t = PpoConfig::default().gae_lambda)]
    pub gae_lambda: f64,
    /// Surrogate clipping range.
    #[arg(long, default_value_t = PpoConfig::default().clip)]
    pub clip: f64,
    /// Value-loss weight.
    #[arg(long, default_value_t = PpoConfig::default().vf_coef)]
    pub vf_coef: f64,
    /// Entropy-bonus weight.
    #[arg(long, default_value_t = PpoConfig::default().ent_coef)]
    pub ent_coef: f64,
    /// Global gradient-norm clip.
    #[arg(long, default_value_t = PpoConfig::default().max_grad_norm)]
    pub max_grad_norm: f64,
    /// Advantages normalised per minibatch.
    #[arg(long, action = clap::ArgAction::Set, default_value_t = PpoConfig::default().normalize_advantage)]
    pub normalize_advantage: bool,
    /// Hidden widths of the actor and of the critic (tanh), comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = PpoConfig::default().hidden)]
    pub hidden: Vec<usize>,
    /// Seeds the weights, the sampling and the envs' resets.
    #[arg(long, default_value_t = PpoConfig::default().seed)]
    pub seed: u64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            steps: 1_000_000,
            n_envs: 1,
            n_steps: 2048,
            batch: 64,
            epochs: 10,
            lr: 3e-4,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            vf_coef: 0.5,
            ent_coef: 0.0,
            max_grad_norm: 0.5,
            normalize_advantage: true,
            hidden: vec![64, 64],
            seed: 0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PpoError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("bad setting: {0}")]
    Setting(String),
    /// The callback asked to stop (a cancelled job).
    #[error("cancelled")]
    Cancelled,
}

/// Progress after each update.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PpoUpdate {
    pub update: usize,
    pub steps: usize,
    /// Mean return of the episodes that ended during this update's rollout.
    pub mean_episode_return: Option<f64>,
    pub episodes: usize,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub steps_per_second: f64,
}

/// An orthogonal `[rows, cols]` matrix times `gain` (Gram-Schmidt on Gaussian draws), as
/// `torch.nn.init.orthogonal_`.
fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut NpRandom) -> Vec<f32> {
    let (n, m) = if rows < cols {
        (rows, cols)
    } else {
        (cols, rows)
    }; // n vectors of length m
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(n);
    while q.len() < n {
        let mut v: Vec<f64> = (0..m)
            .map(|_| crate::policy::standard_normal(rng))
            .collect();
        for u in &q {
            let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
            for (x, y) in v.iter_mut().zip(u) {
                *x -= d * y;
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm > 1e-8 {
            q.push(v.into_iter().map(|x| x / norm).collect());
        }
    }
    let mut w = vec![0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            // rows < cols: the n (= rows) vectors are the rows; else they are the columns.
            let x = if rows < cols { q[r][c] } else { q[c][r] };
            w[r * cols + c] = (gain * x) as f32;
        }
    }
    w
}

/// The initial value of checkpoint tensor `name` of `shape` in an MLP whose last layer is
/// `last`: orthogonal weights (gain √2, `out_gain` for the last layer), zero biases (and a zero
/// log-std).
fn orthogonal_init(
    name: &str,
    shape: &[usize],
    last: usize,
    out_gain: f64,
    rng: &mut NpRandom,
    dev: &Device,
) -> candle_core::Result<Tensor> {
    match *shape {
        [rows, cols] => {
            let gain = if name.starts_with(&format!("mlp.{last}.")) {
                out_gain
            } else {
                2f64.sqrt()
            };
            Tensor::from_vec(orthogonal(rows, cols, gain, rng), (rows, cols), dev)
        }
        _ => Tensor::zeros(shape, DType::F32, dev),
    }
}

/// A tanh [`Mlp`] of `sizes` initialised by [`orthogonal_init`], over its own VarMap.
fn orthogonal_mlp(
    sizes: &[usize],
    out_gain: f64,
    rng: &mut NpRandom,
    dev: &Device,
) -> Result<(Mlp, VarMap), PpoError> {
    let last = sizes.len() - 2;
    let tensors = Mlp::layout("mlp", sizes)
        .into_iter()
        .map(|(name, shape)| {
            let t = orthogonal_init(&name, &shape, last, out_gain, rng, dev)?;
            Ok((name, t))
        })
        .collect::<Result<Vec<_>, PpoError>>()?;
    let varmap = varmap_of(tensors)?;
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, dev);
    Ok((Mlp::new(sizes, Activation::Tanh, vb.pp("mlp"))?, varmap))
}

/// The actor.
enum Actor {
    /// Box actions: the Gaussian MLP policy PPO returns, and the bounds actions are clipped to
    /// when stepping.
    Gaussian {
        policy: Box<GaussianMlp>,
        low: Vec<f32>,
        high: Vec<f32>,
    },
    /// Discrete actions: the categorical policy PPO returns.
    Categorical(Box<CategoricalMlp>),
}

impl Actor {
    /// Action means `[N, d]` or logits `[N, n]` for observations `[N, obs_dim]`.
    fn forward(&self, obs: &Tensor) -> Result<Tensor, PpoError> {
        Ok(match self {
            Actor::Gaussian { policy, .. } => policy.mean(obs)?,
            Actor::Categorical(policy) => policy.logits(obs)?,
        })
    }
}

struct ActorCritic {
    actor: Actor,
    critic: Mlp,
    critic_vars: VarMap,
}

impl ActorCritic {
    /// Log-probabilities `[N]` and entropies `[N]` of `actions` (`[N, d]` f32, or `[N]` u32 for
    /// a categorical head).
    fn evaluate(&self, obs: &Tensor, actions: &Tensor) -> Result<(Tensor, Tensor), PpoError> {
        match &self.actor {
            Actor::Gaussian { policy, .. } => {
                let logp = policy.log_prob(obs, actions)?;
                let ls = policy.log_std();
                let d = ls.dims1()? as f64;
                // Entropy of a diagonal Gaussian: sum(log σ) + d/2 (1 + ln 2π), per row.
                let ent = ls
                    .sum_all()?
                    .affine(1.0, 0.5 * d * (1.0 + (2.0 * std::f64::consts::PI).ln()))?;
                let n = obs.dims2()?.0;
                Ok((logp, ent.broadcast_as(n)?.contiguous()?))
            }
            Actor::Categorical(policy) => Ok(policy.log_prob_entropy(obs, actions)?),
        }
    }

    fn value(&self, obs: &Tensor) -> Result<Tensor, PpoError> {
        Ok(self.critic.forward(obs)?.squeeze(1)?)
    }

    /// What the optimizer trains: the actor's and the critic's VarMaps.
    fn vars(&self) -> Vec<Var> {
        let mut v = match &self.actor {
            Actor::Gaussian { policy, .. } => policy.varmap().all_vars(),
            Actor::Categorical(policy) => policy.varmap().all_vars(),
        };
        v.extend(self.critic_vars.all_vars());
        v
    }

    /// Every parameter in one fixed order (actor layers, critic layers, log-std), the order
    /// the gradient norm is summed in.
    fn parameters(&self) -> Vec<Tensor> {
        let mut t = match &self.actor {
            Actor::Gaussian { policy, .. } => policy.mlp().tensors(),
            Actor::Categorical(policy) => policy.mlp().tensors(),
        };
        t.extend(self.critic.tensors());
        if let Actor::Gaussian { policy, .. } = &self.actor {
            t.push(policy.log_std().clone());
        }
        t
    }
}

/// What PPO returns: its actor as a policy checkpoint (for a Box space a tanh `GaussianMlp`,
/// usable by rollout, eval and DPO; for a Discrete one a tanh `CategoricalMlp`, usable by
/// rollout and eval), the history of updates, and a greedy evaluator.
pub struct PpoResult {
    pub policy: AnyPolicy,
    pub history: Vec<PpoUpdate>,
    /// The bounds a Box space's actions are clipped to (none for a Discrete space).
    bounds: Option<(Vec<f32>, Vec<f32>)>,
    spec: EnvSpec,
}

impl PpoResult {
    /// Deterministic evaluation (mean action, or the most likely discrete action) over
    /// `episodes` episodes seeded `seed..`: the episode returns.
    pub fn evaluate(&self, episodes: usize, seed: u64) -> Result<Vec<f64>, PpoError> {
        let dev = Device::Cpu;
        let mut env = self.spec.build()?;
        let mut out = Vec::with_capacity(episodes);
        for e in 0..episodes {
            let mut obs = env.reset(seed + e as u64);
            let mut ret = 0.0;
            loop {
                let o = Tensor::from_vec(
                    obs.iter().map(|&x| x as f32).collect(),
                    (1, obs.len()),
                    &dev,
                )?;
                let step = match (&self.policy, &self.bounds) {
                    (AnyPolicy::Categorical(policy), _) => {
                        let a = policy.logits(&o)?.squeeze(0)?;
                        env.step(Action::Discrete(a.argmax(0)?.to_scalar::<u32>()?))?
                    }
                    (AnyPolicy::Gaussian(Policy::Mlp(policy)), Some((low, high))) => {
                        let v: Vec<f32> = policy.mean(&o)?.squeeze(0)?.to_vec1()?;
                        let v: Vec<f32> = v
                            .iter()
                            .zip(low)
                            .zip(high)
                            .map(|((x, l), h)| x.clamp(*l, *h))
                            .collect();
                        env.step(Action::Box(&v))?
                    }
                    (AnyPolicy::Gaussian(_), _) => {
                        unreachable!("PPO's Gaussian actor is an MLP with its Box bounds")
                    }
                };
                ret += step.reward;
                obs = step.obs;
                if step.terminated || step.truncated {
                    break;
                }
            }
            out.push(ret);
        }
        Ok(out)
    }
}

/// Trains PPO on `spec`; `on_update` sees each update's statistics.
pub fn train_ppo(
    spec: EnvSpec,
    c: &PpoConfig,
    mut on_update: impl FnMut(&PpoUpdate) -> ControlFlow<()>,
) -> Result<PpoResult, PpoError> {
    // It learns from the env's reward: a registered model has none.
    spec.id.native("PPO")?;
    if c.n_envs == 0 || c.n_steps == 0 || c.batch == 0 || c.epochs == 0 || c.steps == 0 {
        return Err(PpoError::Setting(
            "steps, envs, batch and epochs must be at least 1".into(),
        ));
    }
    if !(c.lr > 0.0 && c.lr.is_finite()) {
        return Err(PpoError::Setting(format!("lr must be > 0, got {}", c.lr)));
    }
    let dev = Device::Cpu;
    let mut rng = NpRandom::from_seed(c.seed);
    let mut envs: Vec<Box<dyn Env>> = (0..c.n_envs)
        .map(|_| spec.build())
        .collect::<Result<_, _>>()?;
    let obs_dim = envs[0].obs_dim();
    let space = envs[0].action_space();
    let mut sizes = vec![obs_dim];
    sizes.extend_from_slice(&c.hidden);
    let (actor, out_dim) = match &space {
        ActionSpace::Box { low, high } => {
            let last = c.hidden.len();
            let policy =
                GaussianMlp::with_init(spec, &c.hidden, Activation::Tanh, |name, shape| {
                    orthogonal_init(name, shape, last, 0.01, &mut rng, &dev)
                })?;
            let actor = Actor::Gaussian {
                policy: Box::new(policy),
                low: low.clone(),
                high: high.clone(),
            };
            (actor, low.len())
        }
        ActionSpace::Discrete(n) => {
            let last = c.hidden.len();
            let policy =
                CategoricalMlp::with_init(spec, &c.hidden, Activation::Tanh, |name, shape| {
                    orthogonal_init(name, shape, last, 0.01, &mut rng, &dev)
                })?;
            (Actor::Categorical(Box::new(policy)), *n as usize)
        }
    };
    let (critic, critic_vars) = orthogonal_mlp(&[sizes, vec![1]].concat(), 1.0, &mut rng, &dev)?;
    let net = ActorCritic {
        actor,
        critic,
        critic_vars,
    };
    let params = net.parameters();
    let mut opt = AdamW::new(
        net.vars(),
        ParamsAdamW {
            lr: c.lr,
            eps: 1e-5,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;

    let act_width = if matches!(space, ActionSpace::Box { .. }) {
        out_dim
    } else {
        1
    };
    let mut obs: Vec<Vec<f64>> = envs
        .iter_mut()
        .enumerate()
        .map(|(i, e)| e.reset(c.seed.wrapping_mul(1000).wrapping_add(i as u64)))
        .collect();
    let mut episode_seed = c.seed.wrapping_mul(1000) + c.n_envs as u64;
    let mut ep_returns = vec![0.0f64; c.n_envs];
    let per_update = c.n_envs * c.n_steps;
    let updates = c.steps.div_ceil(per_update);
    let mut history = Vec::new();
    let mut steps = 0usize;
    let t0 = std::time::Instant::now();
    for update in 1..=updates {
        // Learning rate stays constant (SB3's default schedule).
        let n = per_update;
        let (mut b_obs, mut b_act) = (
            Vec::with_capacity(n * obs_dim),
            Vec::with_capacity(n * act_width),
        );
        let (mut b_logp, mut b_val, mut b_rew, mut b_done) =
            (vec![0f32; n], vec![0f32; n], vec![0f32; n], vec![0f32; n]);
        let mut finished = Vec::new();
        for t in 0..c.n_steps {
            let o = Tensor::from_vec(
                obs.iter().flatten().map(|&x| x as f32).collect(),
                (c.n_envs, obs_dim),
                &dev,
            )?;
            let out = net.actor.forward(&o)?;
            let values: Vec<f32> = net.value(&o)?.to_vec1()?;
            // Sample, then score the samples with the same code the update uses.
            let (acts_f32, acts_u32): (Vec<f32>, Vec<u32>) = match &net.actor {
                Actor::Gaussian { policy, .. } => {
                    let mean: Vec<f32> = out.flatten_all()?.to_vec1()?;
                    let std: Vec<f32> = policy.log_std().exp()?.to_vec1()?;
                    let a = mean
                        .iter()
                        .enumerate()
                        .map(|(k, m)| {
                            m + std[k % out_dim] * crate::policy::standard_normal(&mut rng) as f32
                        })
                        .collect();
                    (a, Vec::new())
                }
                Actor::Categorical(_) => {
                    // As `CategoricalMlp::act` samples: one uniform per env, inverse CDF.
                    let probs: Vec<Vec<f32>> = candle_nn::ops::softmax(&out, 1)?.to_vec2()?;
                    let a = probs.iter().map(|p| sample(p, &mut rng)).collect();
                    (Vec::new(), a)
                }
            };
            let a_tensor = if acts_u32.is_empty() {
                Tensor::from_vec(acts_f32.clone(), (c.n_envs, out_dim), &dev)?
            } else {
                Tensor::from_vec(acts_u32.clone(), c.n_envs, &dev)?
            };
            let (logp, _) = net.evaluate(&o, &a_tensor)?;
            let logp: Vec<f32> = logp.to_vec1()?;
            for i in 0..c.n_envs {
                let k = t * c.n_envs + i;
                b_obs.extend(obs[i].iter().map(|&x| x as f32));
                let step = match &net.actor {
                    Actor::Gaussian { low, high, .. } => {
                        let a = &acts_f32[i * out_dim..(i + 1) * out_dim];
                        b_act.extend_from_slice(a);
                        let clipped: Vec<f32> = a
                            .iter()
                            .zip(low)
                            .zip(high)
                            .map(|((x, l), h)| x.clamp(*l, *h))
                            .collect();
                        envs[i].step(Action::Box(&clipped))?
                    }
                    Actor::Categorical(_) => {
                        b_act.push(acts_u32[i] as f32);
                        envs[i].step(Action::Discrete(acts_u32[i]))?
                    }
                };
                let mut r = step.reward;
                ep_returns[i] += step.reward;
                b_logp[k] = logp[i];
                b_val[k] = values[i];
                if step.truncated && !step.terminated {
                    // Time limit, not failure: the future is still worth V(final observation).
                    let fo = Tensor::from_vec(
                        step.obs.iter().map(|&x| x as f32).collect(),
                        (1, obs_dim),
                        &dev,
                    )?;
                    r += c.gamma * net.value(&fo)?.to_vec1::<f32>()?[0] as f64;
                }
                b_rew[k] = r as f32;
                if step.terminated || step.truncated {
                    b_done[k] = 1.0;
                    finished.push(ep_returns[i]);
                    ep_returns[i] = 0.0;
                    obs[i] = envs[i].reset(episode_seed);
                    episode_seed += 1;
                } else {
                    obs[i] = step.obs;
                }
            }
        }
        steps += n;
        // GAE over each env's sequence, bootstrapped from the value of the next observation.
        let o = Tensor::from_vec(
            obs.iter().flatten().map(|&x| x as f32).collect(),
            (c.n_envs, obs_dim),
            &dev,
        )?;
        let next_values: Vec<f32> = net.value(&o)?.to_vec1()?;
        let mut adv = vec![0f32; n];
        for (i, &bootstrap) in next_values.iter().enumerate() {
            let mut last = 0f64;
            for t in (0..c.n_steps).rev() {
                let k = t * c.n_envs + i;
                let next_v = if t + 1 == c.n_steps {
                    bootstrap
                } else {
                    b_val[k + c.n_envs]
                } as f64;
                let not_done = 1.0 - b_done[k] as f64;
                let delta = b_rew[k] as f64 + c.gamma * next_v * not_done - b_val[k] as f64;
                last = delta + c.gamma * c.gae_lambda * not_done * last;
                adv[k] = last as f32;
            }
        }
        let returns: Vec<f32> = adv.iter().zip(&b_val).map(|(a, v)| a + v).collect();

        let all_obs = Tensor::from_vec(b_obs, (n, obs_dim), &dev)?;
        let all_act = if matches!(net.actor, Actor::Gaussian { .. }) {
            Tensor::from_vec(b_act, (n, out_dim), &dev)?
        } else {
            Tensor::from_vec(
                b_act.iter().map(|&x| x as u32).collect::<Vec<u32>>(),
                n,
                &dev,
            )?
        };
        let (all_logp, all_adv, all_ret) = (
            Tensor::from_vec(b_logp, n, &dev)?,
            Tensor::from_vec(adv, n, &dev)?,
            Tensor::from_vec(returns, n, &dev)?,
        );
        let mut idx: Vec<u32> = (0..n as u32).collect();
        let (mut pl, mut vl, mut en, mut kl, mut cf, mut mb) = (0.0, 0.0, 0.0, 0.0, 0.0, 0usize);
        for _ in 0..c.epochs {
            super::bc::shuffle(&mut idx, &mut rng);
            for chunk in idx.chunks(c.batch) {
                let ix = Tensor::from_vec(chunk.to_vec(), chunk.len(), &dev)?;
                let (o, a) = (all_obs.index_select(&ix, 0)?, all_act.index_select(&ix, 0)?);
                let (old, mut adv_mb, ret) = (
                    all_logp.index_select(&ix, 0)?,
                    all_adv.index_select(&ix, 0)?,
                    all_ret.index_select(&ix, 0)?,
                );
                if c.normalize_advantage && chunk.len() > 1 {
                    let mean = adv_mb.mean_all()?;
                    let std = adv_mb
                        .broadcast_sub(&mean)?
                        .sqr()?
                        .sum_all()?
                        .affine(1.0 / (chunk.len() as f64 - 1.0), 0.0)?
                        .sqrt()?;
                    adv_mb = adv_mb
                        .broadcast_sub(&mean)?
                        .broadcast_div(&std.affine(1.0, 1e-8)?)?;
                }
                let (logp, ent) = net.evaluate(&o, &a)?;
                let log_ratio = (&logp - &old)?;
                let ratio = log_ratio.exp()?;
                let s1 = (&ratio * &adv_mb)?;
                let s2 = (ratio.clamp(1.0 - c.clip, 1.0 + c.clip)? * &adv_mb)?;
                let policy_loss = s1.minimum(&s2)?.mean_all()?.neg()?;
                let value_loss = (net.value(&o)? - &ret)?.sqr()?.mean_all()?;
                let entropy = ent.mean_all()?;
                let loss = ((&policy_loss + value_loss.affine(c.vf_coef, 0.0)?)?
                    - entropy.affine(c.ent_coef, 0.0)?)?;
                let mut grads = loss.backward()?;
                // Clip the global gradient norm.
                let mut sq = 0f64;
                for p in &params {
                    if let Some(g) = grads.get(p) {
                        sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
                    }
                }
                let norm = sq.sqrt();
                if norm > c.max_grad_norm {
                    let scale = c.max_grad_norm / (norm + 1e-6);
                    for p in &params {
                        if let Some(g) = grads.remove(p) {
                            grads.insert(p, g.affine(scale, 0.0)?);
                        }
                    }
                }
                opt.step(&grads)?;
                pl += policy_loss.to_scalar::<f32>()? as f64;
                vl += value_loss.to_scalar::<f32>()? as f64;
                en += entropy.to_scalar::<f32>()? as f64;
                // (r - 1) - log r: an unbiased, non-negative KL estimate.
                kl += ((&ratio - 1.0)? - &log_ratio)?
                    .mean_all()?
                    .to_scalar::<f32>()? as f64;
                cf += ratio
                    .affine(1.0, -1.0)?
                    .abs()?
                    .gt(c.clip)?
                    .to_dtype(candle_core::DType::F32)?
                    .mean_all()?
                    .to_scalar::<f32>()? as f64;
                mb += 1;
            }
        }
        let u = PpoUpdate {
            update,
            steps,
            mean_episode_return: (!finished.is_empty())
                .then(|| finished.iter().sum::<f64>() / finished.len() as f64),
            episodes: finished.len(),
            policy_loss: pl / mb as f64,
            value_loss: vl / mb as f64,
            entropy: en / mb as f64,
            approx_kl: kl / mb as f64,
            clip_fraction: cf / mb as f64,
            steps_per_second: steps as f64 / t0.elapsed().as_secs_f64(),
        };
        let go_on = on_update(&u);
        history.push(u);
        if go_on.is_break() {
            return Err(PpoError::Cancelled);
        }
    }
    let provenance =
        serde_json::json!({ "trained_by": "pairlab train ppo", "ppo": c, "steps": steps });
    let (policy, bounds) = match net.actor {
        Actor::Gaussian {
            mut policy,
            low,
            high,
        } => {
            policy.config.provenance = provenance;
            (AnyPolicy::Gaussian(Policy::Mlp(*policy)), Some((low, high)))
        }
        Actor::Categorical(mut policy) => {
            policy.config.provenance = provenance;
            (AnyPolicy::Categorical(*policy), None)
        }
    };
    Ok(PpoResult {
        policy,
        history,
        bounds,
        spec,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orthogonal_matrices_are_orthogonal() {
        let mut rng = NpRandom::from_seed(0);
        for (r, c) in [(4, 6), (6, 4), (5, 5)] {
            let w = orthogonal(r, c, 1.0, &mut rng);
            let (n, m) = (r.min(c), r.max(c));
            // The n short-side vectors are orthonormal.
            for a in 0..n {
                for b in 0..n {
                    let d: f64 = (0..m)
                        .map(|k| {
                            let (x, y) = if r < c {
                                (w[a * c + k], w[b * c + k])
                            } else {
                                (w[k * c + a], w[k * c + b])
                            };
                            x as f64 * y as f64
                        })
                        .sum();
                    let want = if a == b { 1.0 } else { 0.0 };
                    assert!((d - want).abs() < 1e-5, "({r},{c}) {a}.{b} = {d}");
                }
            }
        }
    }
}
