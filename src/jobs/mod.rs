//! Durable jobs: what the admin page launches. A job is a row in the database
//! ([`crate::store::jobs`]); a worker ([`worker`]) claims it atomically, runs it on a blocking
//! thread (never on the async runtime), reports progress, metrics and log lines, heartbeats,
//! and leaves a final state: succeeded, failed (with the error) or cancelled. Files a job makes
//! go to `<data>/jobs/<id>/` and are recorded as artifacts once complete.

pub mod limits;
pub mod worker;

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::data::objects::Objects;
use crate::data::prefs::{LoadedPair, Score, load_pairs};
use crate::learn::bc::{BcArch, BcConfig, train_bc};
use crate::learn::dpo::{DpoConfig, DpoLoss, Variant, train_dpo};
use crate::learn::eval::{EvalSummary, evaluate, paired};
use crate::learn::ppo::{PpoConfig, train_ppo};
use crate::learn::select::{self, CandidateConfig, Strategy};
use crate::project::dataset::{Selection, Sources};
use crate::project::ingest::{AddPairs, prepare};
use crate::render::job::RenderChoice;
use crate::rollout::{PolicyChoice, RolloutConfig, rollout_to_file};
use crate::sim::{EnvId, EnvSpec};
use crate::store::stats::LabelFilter;
use crate::store::{Store, catalog, jobs as db};

/// A job and its parameters, as the API takes them: `{"kind": ..., "params": {...}}`. Every
/// parameter has the paper's default.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "kind", content = "params", rename_all = "snake_case")]
pub enum JobSpec {
    GeneratePairs(GeneratePairs),
    TrainDpo(TrainDpo),
    TrainBc(TrainBc),
    TrainPpo(TrainPpo),
    Evaluate(Evaluate),
    ImportMinari(ImportMinari),
    RenderPairs(RenderPairs),
    DpoSearch(DpoSearch),
    ActiveLearning(ActiveLearning),
}

impl JobSpec {
    pub fn kind(&self) -> &'static str {
        match self {
            JobSpec::GeneratePairs(_) => "generate_pairs",
            JobSpec::TrainDpo(_) => "train_dpo",
            JobSpec::TrainBc(_) => "train_bc",
            JobSpec::TrainPpo(_) => "train_ppo",
            JobSpec::Evaluate(_) => "evaluate",
            JobSpec::ImportMinari(_) => "import_minari",
            JobSpec::RenderPairs(_) => "render_pairs",
            JobSpec::DpoSearch(_) => "dpo_search",
            JobSpec::ActiveLearning(_) => "active_learning",
        }
    }

    /// Checks what can be checked before queueing and again before running: every count in
    /// its range ([`limits`]), the memory and disk a job plans against what `m` has free,
    /// settings that could only fail later, files that must exist.
    pub fn check(&self, m: &limits::Machine) -> Result<(), String> {
        self.bounds(m)?;
        self.settings()
    }

    /// Ranges and resource estimates ([`limits`]).
    fn bounds(&self, m: &limits::Machine) -> Result<(), String> {
        use limits::{
            Estimate, MAX_BATCH, MAX_EPISODES, MAX_EPOCHS, MAX_PAIRS, MAX_ROUNDS, MAX_STEPS, range,
        };
        let base_env = |p: &str| {
            crate::policy::read_config(Path::new(p))
                .ok()
                .map(|c| c.env_id)
        };
        match self {
            JobSpec::GeneratePairs(g) => {
                range("pairs", g.pairs, 1, MAX_PAIRS)?;
                range("labels_per_pair", g.labels_per_pair as usize, 0, 1_000)?;
                if let Ok(env) = g.env.parse::<EnvId>() {
                    Estimate::pairs(env, g.pairs, g.render)
                        .fits(&format!("generate_pairs of {} {env} pairs", g.pairs), m)?;
                }
            }
            JobSpec::TrainDpo(d) => {
                range("epochs", d.epochs, 1, MAX_EPOCHS)?;
                range("batch", d.batch, 1, MAX_BATCH)?;
                range("eval_episodes", d.eval_episodes, 0, MAX_EPISODES)?;
                range(
                    "final_eval_episodes",
                    d.final_eval_episodes,
                    0,
                    MAX_EPISODES,
                )?;
            }
            JobSpec::TrainBc(b) => {
                range("epochs", b.epochs, 1, MAX_EPOCHS)?;
                range("batch", b.batch, 1, MAX_BATCH)?;
            }
            JobSpec::TrainPpo(p) => {
                range("steps", p.steps, 1, MAX_STEPS)?;
                range("n_envs", p.n_envs, 1, 4_096)?;
                range("eval_episodes", p.eval_episodes, 0, MAX_EPISODES)?;
                if let Ok(env) = p.env.parse::<EnvId>()
                    && let Ok(e) = EnvSpec::new(env).build()
                {
                    Estimate::ppo(p.n_envs, e.obs_dim(), e.action_space().dim())
                        .fits(&format!("train_ppo with {} envs", p.n_envs), m)?;
                }
            }
            JobSpec::Evaluate(e) => range("episodes", e.episodes, 2, MAX_EPISODES)?,
            JobSpec::ImportMinari(_) => {}
            JobSpec::RenderPairs(r) => range("pairs", r.pairs, 1, 10_000)?,
            JobSpec::DpoSearch(s) => {
                range("trials", s.trials, 1, 200)?;
                range("epochs", s.epochs, 1, MAX_EPOCHS)?;
                range("eval_episodes", s.eval_episodes, 0, MAX_EPISODES)?;
                range(
                    "final_eval_episodes",
                    s.final_eval_episodes,
                    0,
                    MAX_EPISODES,
                )?;
            }
            JobSpec::ActiveLearning(a) => {
                for &size in &a.sizes {
                    range("sizes", size, 1, MAX_PAIRS)?;
                }
                range("seed_pairs", a.seed_pairs, 0, MAX_PAIRS)?;
                range("rounds", a.rounds, 1, MAX_ROUNDS)?;
                range("batch", a.batch, 1, MAX_PAIRS)?;
                range("pool", a.pool, 1, MAX_PAIRS)?;
                range("epochs", a.epochs, 1, MAX_EPOCHS)?;
                range("eval_episodes", a.eval_episodes, 0, MAX_EPISODES)?;
                range(
                    "final_eval_episodes",
                    a.final_eval_episodes,
                    2,
                    MAX_EPISODES,
                )?;
                if a.on_policy
                    && let Some(env) = base_env(&a.base)
                {
                    Estimate::pairs(env, a.pool, false)
                        .fits(&format!("an on-policy pool of {} pairs", a.pool), m)?;
                }
            }
        }
        Ok(())
    }

    /// Settings that could only fail later, and files that must exist.
    fn settings(&self) -> Result<(), String> {
        let exists = |what: &str, p: &str| {
            if Path::new(p).exists() {
                Ok(())
            } else {
                Err(format!("{what} {p:?} does not exist on the server"))
            }
        };
        match self {
            JobSpec::GeneratePairs(g) => {
                let env = g.env.parse::<EnvId>().map_err(|e| e.to_string())?;
                if let Some(w) = g.branch {
                    let max = EnvSpec::new(env)
                        .build()
                        .map_err(|e| e.to_string())?
                        .max_episode_steps();
                    if w == 0 || w > max || matches!(g.policy.as_str(), "random" | "zero") {
                        return Err(format!(
                            "branch {w}: a branch window needs a checkpoint policy and 1 to {max} steps ({env})"
                        ));
                    }
                }
                if !(g.temperature > 0.0 && g.temperature.is_finite()) {
                    return Err(format!("temperature must be > 0, got {}", g.temperature));
                }
                if !matches!(g.policy.as_str(), "random" | "zero") {
                    exists("policy checkpoint", &g.policy)?;
                }
                Ok(())
            }
            JobSpec::TrainDpo(d) => {
                exists("base checkpoint", &d.base)?;
                d.variant.parse::<Variant>().map_err(|e| e.to_string())?;
                if d.epochs == 0 || d.batch == 0 {
                    return Err("epochs and batch must be at least 1".into());
                }
                if !(d.beta > 0.0 && d.beta.is_finite() && d.lr > 0.0 && d.lr.is_finite()) {
                    return Err(format!(
                        "beta and lr must be > 0 (beta {}, lr {})",
                        d.beta, d.lr
                    ));
                }
                if !(d.lambda >= 0.0 && d.lambda.is_finite()) {
                    return Err(format!("lambda must be >= 0, got {}", d.lambda));
                }
                if let Some(a) = d.min_agreement
                    && !(0.0..=1.0).contains(&a)
                {
                    return Err(format!("min_agreement must be in [0, 1], got {a}"));
                }
                Ok(())
            }
            JobSpec::TrainBc(b) => {
                exists("demonstrations", &b.data)?;
                b.arch.parse::<BcArch>().map_err(|e| e.to_string())?;
                Ok(())
            }
            JobSpec::TrainPpo(p) => {
                p.env.parse::<EnvId>().map_err(|e| e.to_string())?;
                if p.steps == 0 || p.n_envs == 0 {
                    return Err("steps and n_envs must be at least 1".into());
                }
                Ok(())
            }
            JobSpec::Evaluate(e) => {
                exists("checkpoint", &e.checkpoint)?;
                if e.episodes < 2 {
                    return Err("episodes must be at least 2 (for a confidence interval)".into());
                }
                Ok(())
            }
            JobSpec::ImportMinari(m) => exists("dataset", &m.dataset),
            JobSpec::ActiveLearning(a) => {
                exists("base checkpoint", &a.base)?;
                a.variant.parse::<Variant>().map_err(|e| e.to_string())?;
                if a.strategies.is_empty() {
                    return Err(
                        "strategies must name at least one of random, gap, uncertainty".into(),
                    );
                }
                match a.mode {
                    ActiveMode::Sweep => {
                        if a.sizes.is_empty() || a.sizes.contains(&0) {
                            return Err(
                                "sizes must be a non-empty list of positive dataset sizes".into()
                            );
                        }
                    }
                    ActiveMode::Iterative => {
                        if a.rounds == 0 || a.batch == 0 || a.seed_pairs < 2 {
                            return Err(format!(
                                "iterative active learning needs rounds >= 1, batch >= 1 and seed_pairs >= 2 (rounds {}, batch {}, seed_pairs {})",
                                a.rounds, a.batch, a.seed_pairs
                            ));
                        }
                        if a.on_policy && a.pool < a.batch.max(a.seed_pairs) {
                            return Err(format!(
                                "pool ({}) must hold at least batch ({}) and seed_pairs ({}) candidates",
                                a.pool, a.batch, a.seed_pairs
                            ));
                        }
                        if let Some(t) = a.temperature
                            && !(t > 0.0 && t.is_finite())
                        {
                            return Err(format!("temperature must be > 0, got {t}"));
                        }
                        if a.branch == Some(0) {
                            return Err("branch must be at least 1 step (or null)".into());
                        }
                    }
                }
                if a.final_eval_episodes < 2 {
                    return Err(
                        "final_eval_episodes must be at least 2 (for a confidence interval)".into(),
                    );
                }
                Ok(())
            }
            JobSpec::DpoSearch(s) => {
                exists("base checkpoint", &s.base)?;
                s.variant.parse::<Variant>().map_err(|e| e.to_string())?;
                if s.trials == 0 || s.trials > 200 || s.epochs == 0 {
                    return Err("trials must be 1 to 200 and epochs at least 1".into());
                }
                if !(s.lr_min > 0.0
                    && s.lr_min < s.lr_max
                    && s.beta_min > 0.0
                    && s.beta_min < s.beta_max
                    && s.lambda_min > 0.0
                    && s.lambda_min <= s.lambda_max
                    && s.lambda_max.is_finite())
                {
                    return Err(
                        "the search ranges need 0 < lr_min < lr_max, 0 < beta_min < beta_max and 0 < lambda_min <= lambda_max"
                            .into(),
                    );
                }
                Ok(())
            }
            JobSpec::RenderPairs(_) => Ok(()),
        }
    }
}

fn d<T: serde::de::DeserializeOwned>(v: Value) -> T {
    serde_json::from_value(v).expect("valid default")
}

/// Pairs from one start state each, from a policy at a temperature (the paper: 1.25 Pusher).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeneratePairs {
    /// random, zero, or a checkpoint path on the server.
    pub policy: String,
    #[serde(default = "pusher")]
    pub env: String,
    #[serde(default = "twenty")]
    pub pairs: usize,
    #[serde(default = "t125")]
    pub temperature: f32,
    #[serde(default)]
    pub seed: u64,
    /// Render the videos now; otherwise the server renders ahead of the labelers (a
    /// `render_pairs` job whenever fewer than a few pairs are ready).
    #[serde(default = "yes")]
    pub render: bool,
    /// Human labels wanted per pair; 0: synthetic labels only (never rendered or shown).
    #[serde(default = "one")]
    pub labels_per_pair: u32,
    #[serde(default = "tenth")]
    pub gold_fraction: f64,
    #[serde(default = "twentieth")]
    pub repeat_fraction: f64,
    /// Branch pairs: the noise only in a window of this many steps, the mean elsewhere
    /// (`rollout --branch`). Absent: the paper's whole-episode sampling.
    #[serde(default)]
    pub branch: Option<usize>,
    /// What the synthetic labels compare: `return` (the paper's) or `task` (the return without
    /// the noise's own control cost, `label synthetic --score task`).
    #[serde(default)]
    pub score: Score,
}

fn pusher() -> String {
    "Pusher-v5".into()
}
fn twenty() -> usize {
    20
}
fn t125() -> f32 {
    1.25
}
fn yes() -> bool {
    true
}
fn one() -> u32 {
    1
}
fn tenth() -> f64 {
    0.1
}
fn twentieth() -> f64 {
    0.05
}

/// DPO on the stored preferences.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainDpo {
    pub base: String,
    #[serde(default = "dpo_variant")]
    pub variant: String,
    #[serde(default = "beta")]
    pub beta: f64,
    #[serde(default = "dpo_lr")]
    pub lr: f64,
    #[serde(default = "dpo_epochs")]
    pub epochs: usize,
    #[serde(default = "dpo_batch")]
    pub batch: usize,
    #[serde(default = "dpo_lambda")]
    pub lambda: f64,
    /// sigmoid (DPO) or ipo.
    #[serde(default = "dpo_loss")]
    pub loss: DpoLoss,
    /// Per-step (length-normalised) log-likelihoods.
    #[serde(default = "dpo_length_norm")]
    pub length_norm: bool,
    /// Train the log-std too (default: frozen).
    #[serde(default)]
    pub train_log_std: bool,
    /// Branch pairs: only the noise window's steps count.
    #[serde(default = "yes")]
    pub window_only: bool,
    /// Which labels: human, synthetic or both.
    #[serde(default = "human")]
    pub labels: Sources,
    #[serde(default)]
    pub min_agreement: Option<f64>,
    #[serde(default)]
    pub labeler: Option<String>,
    /// Evaluation episodes after each epoch on the selection seeds (1,000,000..): the best
    /// epoch, 0 (the base) included, is kept.
    #[serde(default = "dpo_eval_episodes")]
    pub eval_episodes: usize,
    /// Evaluation of the result and of the base afterwards on the same fresh seeds, for the
    /// results table with the paired difference.
    #[serde(default = "final_episodes")]
    pub final_eval_episodes: usize,
    /// First seed of the final evaluation (apart from the selection seeds and from
    /// generate_pairs' default start states).
    #[serde(default = "final_seed")]
    pub final_eval_seed: u64,
    #[serde(default)]
    pub seed: u64,
}

fn dpo_variant() -> String {
    DpoConfig::default().variant.to_string()
}
fn dpo_batch() -> usize {
    DpoConfig::default().batch
}
// DPO's defaults live in `DpoConfig::default`; the job takes them from there.
fn beta() -> f64 {
    DpoConfig::default().beta
}
fn dpo_lr() -> f64 {
    DpoConfig::default().lr
}
fn dpo_lambda() -> f64 {
    DpoConfig::default().lambda
}
fn dpo_loss() -> DpoLoss {
    DpoConfig::default().loss
}
fn dpo_length_norm() -> bool {
    DpoConfig::default().length_norm
}
fn dpo_eval_episodes() -> usize {
    DpoConfig::default().eval_episodes
}
fn dpo_epochs() -> usize {
    DpoConfig::default().epochs
}
fn final_episodes() -> usize {
    500
}
fn final_seed() -> u64 {
    2_000_000
}
fn ten() -> usize {
    10
}
fn human() -> Sources {
    Sources::Human
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainBc {
    /// A pairlab trajectory file on the server.
    pub data: String,
    #[serde(default = "twenty")]
    pub epochs: usize,
    #[serde(default = "sixty_four")]
    pub batch: usize,
    #[serde(default = "bc_lr")]
    pub lr: f64,
    #[serde(default = "mlp")]
    pub arch: String,
    #[serde(default)]
    pub seed: u64,
}

fn sixty_four() -> usize {
    64
}
fn bc_lr() -> f64 {
    3e-3
}
fn mlp() -> String {
    "mlp".into()
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainPpo {
    #[serde(default = "pusher")]
    pub env: String,
    #[serde(default = "million")]
    pub steps: usize,
    #[serde(default = "four")]
    pub n_envs: usize,
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "twenty")]
    pub eval_episodes: usize,
}

fn million() -> usize {
    1_000_000
}
fn four() -> usize {
    4
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Evaluate {
    pub checkpoint: String,
    #[serde(default = "hundred")]
    pub episodes: usize,
    #[serde(default)]
    pub seed: u64,
    /// The policy it was fine-tuned from (its change is shown against it).
    #[serde(default)]
    pub base: Option<String>,
    #[serde(default)]
    pub name: Option<String>,
}

fn hundred() -> usize {
    100
}

/// The paper's coarse-to-fine search: `trials` random (lr, beta) draws (lr log-uniform, beta
/// uniform in the ranges), then a grid around the best: lr times 1 ± `lr_step`, beta ± `beta_step`
/// (the paper's fine grid stepped lr by 0.5e-6 around 5e-6 and beta by 0.05). Each trial is a
/// DPO run scored by its best epoch's evaluation return; the best trial's policy is kept and
/// evaluated against the base.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DpoSearch {
    pub base: String,
    #[serde(default = "dpo_variant")]
    pub variant: String,
    #[serde(default = "human")]
    pub labels: Sources,
    #[serde(default)]
    pub min_agreement: Option<f64>,
    #[serde(default = "eight")]
    pub trials: usize,
    #[serde(default = "yes")]
    pub refine: bool,
    #[serde(default = "lr_min")]
    pub lr_min: f64,
    #[serde(default = "lr_max")]
    pub lr_max: f64,
    #[serde(default = "beta_min")]
    pub beta_min: f64,
    #[serde(default = "beta_max")]
    pub beta_max: f64,
    #[serde(default = "tenth")]
    pub lr_step: f64,
    #[serde(default = "beta_step")]
    pub beta_step: f64,
    /// The KL weight's range (regularized only; log-uniform), stepped ×/÷ 2 in the grid.
    #[serde(default = "lambda_min")]
    pub lambda_min: f64,
    #[serde(default = "lambda_max")]
    pub lambda_max: f64,
    /// Epochs per trial (the paper's 10); every epoch, 0 included, is a candidate, so the
    /// search also chooses how long to train.
    #[serde(default = "dpo_epochs")]
    pub epochs: usize,
    #[serde(default = "dpo_loss")]
    pub loss: DpoLoss,
    #[serde(default = "dpo_length_norm")]
    pub length_norm: bool,
    #[serde(default = "dpo_eval_episodes")]
    pub eval_episodes: usize,
    /// The winner and the base on fresh seeds (`final_eval_seed..`), paired.
    #[serde(default = "final_episodes")]
    pub final_eval_episodes: usize,
    #[serde(default = "final_seed")]
    pub final_eval_seed: u64,
    #[serde(default)]
    pub seed: u64,
}

fn lambda_min() -> f64 {
    0.01
}
fn lambda_max() -> f64 {
    10.0
}

fn eight() -> usize {
    8
}
fn lr_min() -> f64 {
    1e-6
}
fn lr_max() -> f64 {
    3e-5
}
fn beta_min() -> f64 {
    0.05
}
fn beta_max() -> f64 {
    1.0
}
fn beta_step() -> f64 {
    0.05
}

/// How an active-learning job grows its dataset.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActiveMode {
    /// The paper's Algorithm 1: one ordering per strategy, fixed by the base policy; DPO on
    /// each prefix of `sizes`.
    #[default]
    Sweep,
    /// Rounds: `batch` more pairs chosen by the current policy (the last round's result),
    /// then DPO retrained from the base on every pair chosen so far, evaluated, and made the
    /// current policy. With `on_policy`, each round's candidates are fresh pairs rolled out
    /// from the current policy and labelled synthetically.
    Iterative,
}

/// The paper's active learning. `sweep` (its Algorithm 1): the dataset starts with
/// `seed_pairs` (5) random pairs, the same for every strategy, and grows to each size with the
/// pairs each strategy picks next — `random`, `gap` (largest return gap first, the paper's),
/// `uncertainty` (the base policy's own smallest |log pi(chosen) - log pi(rejected)| first,
/// the design the paper names as better) — DPO trained on each. `iterative`: the same start,
/// then `rounds` rounds that re-select by the current policy (see [`ActiveMode`]). Every
/// result is evaluated paired with the base on the same held-out seeds
/// (`final_eval_seed..`), as a curve of the paired difference (with its 95% CI) against the
/// label budget.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActiveLearning {
    pub base: String,
    #[serde(default)]
    pub mode: ActiveMode,
    /// `sweep`: the dataset sizes.
    #[serde(default = "sweep_sizes")]
    pub sizes: Vec<usize>,
    /// Random pairs every strategy starts from (the paper's 5).
    #[serde(default = "five")]
    pub seed_pairs: usize,
    #[serde(default = "strategies")]
    pub strategies: Vec<Strategy>,
    /// `iterative`: rounds after the seed pairs.
    #[serde(default = "four")]
    pub rounds: usize,
    /// `iterative`: pairs added per round.
    #[serde(default = "twenty_five")]
    pub batch: usize,
    /// `iterative`: candidates are fresh pairs from the current policy each round (synthetic
    /// labels by `score`) instead of the stored labelled pairs.
    #[serde(default)]
    pub on_policy: bool,
    /// `on_policy`: candidate pairs rolled out per round.
    #[serde(default = "two_hundred")]
    pub pool: usize,
    /// `on_policy`: the pairs' noise scale (default: the paper's for the env, 1.25 Pusher,
    /// 0.33 Humanoid).
    #[serde(default)]
    pub temperature: Option<f32>,
    /// `on_policy`: a branch window (`rollout --group 2`'s default, 1 step); `null` samples
    /// whole episodes.
    #[serde(default = "default_branch")]
    pub branch: Option<usize>,
    /// `on_policy`: what the synthetic labels compare.
    #[serde(default)]
    pub score: Score,
    /// Synthetic by default: a sweep needs the largest size's labels.
    #[serde(default = "synthetic")]
    pub labels: Sources,
    #[serde(default = "dpo_variant")]
    pub variant: String,
    #[serde(default = "beta")]
    pub beta: f64,
    #[serde(default = "dpo_lr")]
    pub lr: f64,
    #[serde(default = "ten")]
    pub epochs: usize,
    /// Per-epoch evaluation episodes (picks each run's kept epoch, on the selection seeds).
    #[serde(default = "hundred")]
    pub eval_episodes: usize,
    /// The evaluation of each run's result and of the base, on the same seeds.
    #[serde(default = "two_hundred")]
    pub final_eval_episodes: usize,
    #[serde(default = "final_seed")]
    pub final_eval_seed: u64,
    #[serde(default)]
    pub seed: u64,
}

fn twenty_five() -> usize {
    25
}
fn two_hundred() -> usize {
    200
}
fn default_branch() -> Option<usize> {
    Some(crate::rollout::DEFAULT_BRANCH_WINDOW)
}
fn five() -> usize {
    5
}
fn sweep_sizes() -> Vec<usize> {
    vec![5, 10, 25, 50, 100]
}
fn strategies() -> Vec<Strategy> {
    vec![Strategy::Random, Strategy::Gap, Strategy::Uncertainty]
}
fn synthetic() -> Sources {
    Sources::Synthetic
}

/// Renders the oldest pairs that want human labels and have no videos yet.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderPairs {
    #[serde(default = "twenty")]
    pub pairs: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImportMinari {
    pub dataset: String,
}

/// The defaults of every job kind (what the admin page's forms start from).
pub fn defaults() -> Value {
    json!({
        "generate_pairs": serde_json::to_value(d::<GeneratePairs>(json!({"policy": "random"}))).unwrap_or_default(),
        "train_dpo": serde_json::to_value(d::<TrainDpo>(json!({"base": ""}))).unwrap_or_default(),
        "train_bc": serde_json::to_value(d::<TrainBc>(json!({"data": ""}))).unwrap_or_default(),
        "train_ppo": serde_json::to_value(d::<TrainPpo>(json!({}))).unwrap_or_default(),
        "evaluate": serde_json::to_value(d::<Evaluate>(json!({"checkpoint": ""}))).unwrap_or_default(),
        "import_minari": {"dataset": ""},
        "active_learning": serde_json::to_value(d::<ActiveLearning>(json!({"base": ""}))).unwrap_or_default(),
        "dpo_search": serde_json::to_value(d::<DpoSearch>(json!({"base": ""}))).unwrap_or_default(),
        "render_pairs": serde_json::to_value(d::<RenderPairs>(json!({}))).unwrap_or_default(),
    })
}

/// How a job ended, short of succeeding.
#[derive(Debug)]
pub enum JobEnd {
    Cancelled,
    Failed(String),
}

impl<E: std::fmt::Display> From<E> for JobEnd {
    fn from(e: E) -> Self {
        JobEnd::Failed(e.to_string())
    }
}

struct Inner {
    progress: f64,
    stage: String,
    metrics: Value,
    last_write: Option<Instant>,
}

/// What a running job reports through. Its methods may be called from any thread.
pub struct Ctx {
    pub id: i64,
    pub store: Store,
    pub objects: Objects,
    /// `<data>/jobs/<id>`: the job's files.
    pub dir: PathBuf,
    rt: tokio::runtime::Handle,
    cancel: std::sync::Arc<AtomicBool>,
    started: Instant,
    inner: Mutex<Inner>,
}

impl Ctx {
    pub fn new(
        id: i64,
        store: Store,
        objects: Objects,
        rt: tokio::runtime::Handle,
        cancel: std::sync::Arc<AtomicBool>,
    ) -> Ctx {
        let dir = objects.root().join("jobs").join(id.to_string());
        Ctx {
            id,
            store,
            objects,
            dir,
            rt,
            cancel,
            started: Instant::now(),
            inner: Mutex::new(Inner {
                progress: 0.0,
                stage: "starting".into(),
                metrics: json!({"series": {}, "curves": {}, "summary": {}}),
                last_write: None,
            }),
        }
    }

    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    pub fn log(&self, line: impl Into<String>) {
        let line = line.into();
        tracing::info!(job = self.id, "{line}");
        if let Err(e) = self.rt.block_on(db::log(&self.store.write, self.id, &line)) {
            tracing::warn!(job = self.id, "job log: {e}");
        }
    }

    /// Adds a point to a curve (e.g. "train_loss" per epoch).
    pub fn point(&self, series: &str, x: f64, y: f64) {
        let mut i = self.inner.lock().expect("job ctx");
        let s = &mut i.metrics["series"][series];
        if !s.is_array() {
            *s = json!([]);
        }
        if let Some(a) = s.as_array_mut() {
            a.push(json!([x, y]));
        }
    }

    /// Adds a point with its 95% CI to one series of a curve:
    /// `metrics.curves[curve] = {"x": x label, "y": y label, "series": {name: [[x, y, ci], ...]}}`.
    pub fn curve_point(&self, curve: &str, axes: [&str; 2], series: &str, point: [f64; 3]) {
        let mut i = self.inner.lock().expect("job ctx");
        let c = &mut i.metrics["curves"][curve];
        if !c.is_object() {
            *c = json!({"x": axes[0], "y": axes[1], "series": {}});
        }
        let s = &mut c["series"][series];
        if !s.is_array() {
            *s = json!([]);
        }
        if let Some(a) = s.as_array_mut() {
            a.push(json!(point));
        }
    }

    pub fn summary(&self, key: &str, value: Value) {
        self.inner.lock().expect("job ctx").metrics["summary"][key] = value;
    }

    pub fn metrics(&self) -> Value {
        self.inner.lock().expect("job ctx").metrics.clone()
    }

    /// Progress in [0, 1] of the whole job, with the current stage; written at most twice a
    /// second. Breaks when the job was cancelled.
    pub fn progress(&self, fraction: f64, stage: &str) -> ControlFlow<()> {
        let write = {
            let mut i = self.inner.lock().expect("job ctx");
            let changed = i.stage != stage;
            i.progress = fraction.clamp(0.0, 1.0);
            i.stage = stage.to_string();
            let due = i.last_write.is_none_or(|t| t.elapsed().as_millis() >= 500);
            if changed || due {
                i.last_write = Some(Instant::now());
                let elapsed = self.started.elapsed().as_secs_f64();
                let eta = (i.progress > 0.01).then(|| elapsed * (1.0 - i.progress) / i.progress);
                Some((i.progress, i.stage.clone(), eta, i.metrics.clone()))
            } else {
                None
            }
        };
        if let Some((p, stage, eta, metrics)) = write {
            match self.rt.block_on(db::heartbeat(
                &self.store.write,
                self.id,
                p,
                &stage,
                eta,
                &metrics,
            )) {
                Ok(true) => self.cancel.store(true, Ordering::Relaxed),
                Ok(false) => {}
                Err(e) => tracing::warn!(job = self.id, "job progress: {e}"),
            }
        }
        if self.cancelled() {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    }

    fn db<F: std::future::Future>(&self, f: F) -> F::Output {
        self.rt.block_on(f)
    }

    fn artifact(
        &self,
        kind: &str,
        path: &Path,
        env: Option<&str>,
        what: &str,
    ) -> Result<i64, JobEnd> {
        Ok(self.db(db::add_artifact(
            &self.store.write,
            Some(self.id),
            kind,
            &path.display().to_string(),
            env,
            what,
        ))?)
    }

    fn evaluation(&self, name: &str, base: Option<&str>, e: &EvalSummary) -> Result<(), JobEnd> {
        self.db(db::add_evaluation(
            &self.store.write,
            Some(self.id),
            name,
            base,
            e,
        ))?;
        Ok(())
    }
}

fn canonical(p: &str) -> String {
    std::fs::canonicalize(p)
        .map(|p| p.display().to_string())
        .unwrap_or_else(|_| p.to_string())
}

fn stop<T, E>(r: Result<T, E>, cancelled: bool) -> Result<T, JobEnd>
where
    E: std::fmt::Display,
{
    r.map_err(|e| {
        if cancelled {
            JobEnd::Cancelled
        } else {
            JobEnd::Failed(e.to_string())
        }
    })
}

/// Saves a checkpoint as `<job dir>/<name>` (`save` writes the files): into `<name>.tmp`,
/// then renamed, so the path never holds half a checkpoint. Returns the path.
fn save_checkpoint(
    ctx: &Ctx,
    name: &str,
    save: impl FnOnce(&Path) -> Result<(), crate::policy::PolicyError>,
) -> Result<PathBuf, JobEnd> {
    let tmp = ctx.dir.join(format!("{name}.tmp"));
    let out = ctx.dir.join(name);
    save(&tmp)?;
    if out.exists() {
        std::fs::remove_dir_all(&out)?;
    }
    std::fs::rename(&tmp, &out)?;
    Ok(out)
}

/// Runs `spec` to its end. Called on a blocking thread.
pub fn run(ctx: &Ctx, spec: &JobSpec) -> Result<(), JobEnd> {
    std::fs::create_dir_all(&ctx.dir)?;
    match spec {
        JobSpec::GeneratePairs(g) => generate_pairs(ctx, g),
        JobSpec::TrainDpo(t) => dpo(ctx, t),
        JobSpec::TrainBc(b) => bc(ctx, b),
        JobSpec::TrainPpo(p) => ppo(ctx, p),
        JobSpec::Evaluate(e) => eval(ctx, e),
        JobSpec::ImportMinari(m) => minari(ctx, m),
        JobSpec::RenderPairs(r) => render_pairs(ctx, r),
        JobSpec::DpoSearch(s) => dpo_search(ctx, s),
        JobSpec::ActiveLearning(a) => active_learning(ctx, a),
    }
}

fn generate_pairs(ctx: &Ctx, g: &GeneratePairs) -> Result<(), JobEnd> {
    let env: EnvId = g.env.parse()?;
    let policy: PolicyChoice = g.policy.parse()?;
    let episodes = 2 * g.pairs;
    let file = ctx.dir.join("pairs.jsonl");
    let config = RolloutConfig {
        spec: EnvSpec::new(env),
        policy,
        episodes,
        seed: g.seed,
        threads: None,
        temperature: g.temperature,
        deterministic: false,
        group: 2,
        branch: g.branch,
    };
    ctx.log(format!(
        "rolling out {} pairs of {env} from {}",
        g.pairs, g.policy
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
        labels_per_pair: g.labels_per_pair,
        render: g.render,
        render_choice: RenderChoice::default(),
        threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        gold_fraction: g.gold_fraction,
        repeat_fraction: g.repeat_fraction,
        seed: g.seed,
        score: g.score,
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
        Some(&g.env),
        &format!("{} pairs from {}", g.pairs, g.policy),
    )?;
    ctx.summary("batch", json!(added.batch));
    ctx.summary("pairs", json!(added.pairs.len()));
    ctx.summary("repeats", json!(added.repeats.len()));
    ctx.summary("mean_return", json!(s.mean_return));
    ctx.log(format!(
        "batch {}: {} pairs ({} repeats){}",
        added.batch,
        added.pairs.len(),
        added.repeats.len(),
        if g.render {
            ", rendered"
        } else {
            ", not rendered (synthetic labels only)"
        }
    ));
    Ok(())
}

/// Writes the selected labels to the job's `preferences.jsonl` (an artifact) and loads them.
fn preferences(
    ctx: &Ctx,
    labels: Sources,
    labeler: Option<String>,
    min_agreement: Option<f64>,
) -> Result<Vec<crate::data::prefs::LoadedPair>, JobEnd> {
    let sel = Selection {
        sources: labels,
        filter: LabelFilter {
            labeler,
            since: None,
            until: None,
        },
        min_agreement,
    };
    let items = ctx.db(crate::project::dataset::items(&ctx.store.read, &sel))?;
    let prefs = ctx.dir.join("preferences.jsonl");
    let n = crate::project::dataset::write_file(&ctx.objects, &items, &prefs)?;
    let which = serde_json::to_value(labels).unwrap_or_default();
    if n < 2 {
        return Err(JobEnd::Failed(format!(
            "only {n} usable preference records for labels={which}; DPO needs at least 2 (label more pairs, or use synthetic labels)"
        )));
    }
    ctx.artifact(
        "preferences",
        &prefs,
        None,
        &format!("{n} preference records"),
    )?;
    ctx.log(format!("{n} preference records (labels: {which})"));
    Ok(load_pairs(&prefs)?)
}

/// Evaluates a fine-tuned checkpoint and its base (deterministic, the same seeds `seed..`) for
/// the results table, with the paired difference.
fn evaluate_against_base(
    ctx: &Ctx,
    out: &Path,
    base: &str,
    episodes: usize,
    seed: u64,
    name: &str,
) -> Result<(), JobEnd> {
    let tuned = evaluate(out, episodes, seed, true, 1.0, None)?;
    let _ = ctx.progress(0.93, "evaluate base");
    let base_eval = evaluate(Path::new(base), episodes, seed, true, 1.0, None)?;
    ctx.evaluation(&format!("base {base}"), None, &base_eval)?;
    ctx.evaluation(
        name,
        Some(base),
        &EvalSummary {
            checkpoint: out.display().to_string(),
            ..tuned.clone()
        },
    )?;
    ctx.summary("eval_return", json!(tuned.mean_return));
    ctx.summary("base_eval_return", json!(base_eval.mean_return));
    ctx.log(format!(
        "evaluation over {episodes} episodes (seeds {seed}..): {:.3} ± {:.3} (base {:.3} ± {:.3})",
        tuned.mean_return, tuned.ci95, base_eval.mean_return, base_eval.ci95
    ));
    if let Ok(p) = paired(&tuned, &base_eval) {
        ctx.log(format!(
            "paired difference: {:+.3} ± {:.3} ({:+.2}%), wins {:.1}%: {}",
            p.mean_diff,
            p.ci95,
            p.change_pct,
            100.0 * p.win_rate,
            if p.significant() {
                "the interval excludes zero"
            } else {
                "within noise"
            }
        ));
        ctx.summary("paired", json!(p));
    }
    Ok(())
}

fn dpo(ctx: &Ctx, t: &TrainDpo) -> Result<(), JobEnd> {
    let variant: Variant = t.variant.parse()?;
    let pairs = preferences(ctx, t.labels, t.labeler.clone(), t.min_agreement)?;
    let config = DpoConfig {
        variant,
        beta: t.beta,
        lr: t.lr,
        epochs: t.epochs,
        batch: t.batch,
        lambda: t.lambda,
        loss: t.loss,
        length_norm: t.length_norm,
        train_log_std: t.train_log_std,
        window_only: t.window_only,
        eval_episodes: t.eval_episodes,
        seed: t.seed,
        ..DpoConfig::default()
    };
    let base = canonical(&t.base);
    let r = train_dpo(Path::new(&base), &pairs, &config, None, |e| {
        let x = e.epoch as f64;
        ctx.point("train_loss", x, e.train_loss);
        if let Some(v) = e.val_loss {
            ctx.point("val_loss", x, v);
        }
        if let Some(v) = e.val_accuracy {
            ctx.point("val_accuracy", x, v);
        }
        if let Some(ev) = &e.eval {
            ctx.point("eval_return", x, ev.mean_return);
        }
        ctx.log(format!(
            "epoch {}: train loss {:.4}, val loss {}, eval return {}",
            e.epoch,
            e.train_loss,
            e.val_loss.map_or("-".into(), |v| format!("{v:.4}")),
            e.eval
                .as_ref()
                .map_or("-".into(), |v| format!("{:.3}", v.mean_return))
        ));
        ctx.progress(
            0.8 * x / t.epochs as f64,
            &format!("epoch {}/{}", e.epoch, t.epochs),
        )
    });
    let (policy, _history, best) = stop(r, ctx.cancelled())?;
    let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
    ctx.summary("best_epoch", json!(best));
    ctx.artifact(
        "checkpoint",
        &out,
        Some(&pairs[0].chosen.env_id.to_string()),
        &format!(
            "DPO {} (beta {}, lr {}) of {base}, best epoch {best}",
            t.variant, t.beta, t.lr
        ),
    )?;
    ctx.log(format!("checkpoint {} (best epoch {best})", out.display()));
    if t.final_eval_episodes >= 2 {
        if ctx.progress(0.85, "evaluate").is_break() {
            return Err(JobEnd::Cancelled);
        }
        evaluate_against_base(
            ctx,
            &out,
            &base,
            t.final_eval_episodes,
            t.final_eval_seed,
            &format!("DPO {} job {}", t.variant, ctx.id),
        )?;
    }
    Ok(())
}

fn bc(ctx: &Ctx, b: &TrainBc) -> Result<(), JobEnd> {
    let demos = crate::data::trajectory::read_jsonl(Path::new(&b.data))?;
    let config = BcConfig {
        epochs: b.epochs,
        batch: b.batch,
        lr: b.lr,
        arch: b.arch.parse()?,
        seed: b.seed,
        ..BcConfig::default()
    };
    ctx.log(format!(
        "behaviour cloning on {} demonstrations from {}",
        demos.len(),
        b.data
    ));
    let r = train_bc(&demos, &config, |e| {
        ctx.point("train_nll", e.epoch as f64, e.train_nll);
        if let Some(v) = e.val_nll {
            ctx.point("val_nll", e.epoch as f64, v);
        }
        ctx.progress(
            e.epoch as f64 / b.epochs as f64,
            &format!("epoch {}/{}", e.epoch, b.epochs),
        )
    });
    let (policy, _) = stop(r, ctx.cancelled())?;
    let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
    let env = demos.first().map(|t| t.env_id.to_string());
    ctx.artifact(
        "checkpoint",
        &out,
        env.as_deref(),
        &format!("BC ({}) on {}", b.arch, b.data),
    )?;
    ctx.log(format!("checkpoint {}", out.display()));
    Ok(())
}

fn ppo(ctx: &Ctx, p: &TrainPpo) -> Result<(), JobEnd> {
    let env: EnvId = p.env.parse()?;
    let config = PpoConfig {
        total_steps: p.steps,
        n_envs: p.n_envs,
        seed: p.seed,
        ..PpoConfig::default()
    };
    ctx.log(format!("PPO on {env} for {} steps", p.steps));
    let r = train_ppo(EnvSpec::new(env), &config, |u| {
        if let Some(r) = u.mean_episode_return {
            ctx.point("episode_return", u.steps as f64, r);
        }
        ctx.progress(
            u.steps as f64 / p.steps as f64,
            &format!("{} steps", u.steps),
        )
    });
    let result = stop(r, ctx.cancelled())?;
    let returns = result.evaluate(p.eval_episodes, 0)?;
    let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
    ctx.summary("eval_return", json!(mean));
    ctx.log(format!(
        "deterministic evaluation over {} episodes: {mean:.3}",
        p.eval_episodes
    ));
    if let Some(policy) = &result.policy {
        let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
        ctx.artifact(
            "checkpoint",
            &out,
            Some(&p.env),
            &format!("PPO actor, {} steps, seed {}", p.steps, p.seed),
        )?;
    }
    Ok(())
}

fn eval(ctx: &Ctx, e: &Evaluate) -> Result<(), JobEnd> {
    let _ = ctx.progress(0.0, "evaluate");
    let checkpoint = canonical(&e.checkpoint);
    let s = evaluate(Path::new(&checkpoint), e.episodes, e.seed, true, 1.0, None)?;
    let base = e.base.as_deref().map(canonical);
    ctx.evaluation(
        e.name.as_deref().unwrap_or(&checkpoint),
        base.as_deref(),
        &s,
    )?;
    ctx.summary("mean_return", json!(s.mean_return));
    ctx.summary("ci95", json!(s.ci95));
    ctx.log(format!(
        "{}: {:.3} ± {:.3} over {} episodes",
        checkpoint, s.mean_return, s.ci95, e.episodes
    ));
    Ok(())
}

fn minari(ctx: &Ctx, m: &ImportMinari) -> Result<(), JobEnd> {
    let out = ctx.dir.join("trajectories.jsonl");
    let s = crate::data::minari::import_to_jsonl(Path::new(&m.dataset), &out, |done, total| {
        let _ = ctx.progress(done as f64 / total.max(1) as f64, "import");
    })?;
    ctx.artifact(
        "trajectories",
        &out,
        None,
        &format!("Minari dataset {}", m.dataset),
    )?;
    ctx.log(format!("imported {:?}", s));
    Ok(())
}

fn render_pairs(ctx: &Ctx, r: &RenderPairs) -> Result<(), JobEnd> {
    let todo = ctx.db(catalog::unrendered(&ctx.store.read, r.pairs as i64))?;
    if todo.is_empty() {
        ctx.log("no pair is waiting for videos");
        return Ok(());
    }
    // Each trajectory once (repeats share them).
    let mut ids: Vec<(i64, String)> = Vec::new();
    for u in &todo {
        for (t, o) in [(u.traj_a, &u.object_a), (u.traj_b, &u.object_b)] {
            if !ids.iter().any(|(x, _)| *x == t) {
                ids.push((t, o.clone()));
            }
        }
    }
    let mut trajs = Vec::with_capacity(ids.len());
    for (_, o) in &ids {
        trajs.push(serde_json::from_slice(&ctx.objects.read(o, "json")?)?);
    }
    let tmp = tempfile::tempdir_in(ctx.objects.root().join("tmp"))?;
    let n = trajs.len();
    let rendered = crate::render::job::render_all(
        &trajs,
        tmp.path(),
        "t",
        RenderChoice::default(),
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        &|k| {
            let _ = ctx.progress(0.95 * k as f64 / n as f64, "render");
        },
    )?;
    let mut videos = Vec::with_capacity(rendered.len());
    for (v, (t, _)) in rendered.iter().zip(&ids) {
        videos.push((
            *t,
            ctx.objects.put_file(&v.video, "mp4")?,
            ctx.objects.put_file(&v.poster, "png")?,
        ));
    }
    let ready = ctx.db(catalog::set_videos(&ctx.store.write, &videos))?;
    ctx.summary("pairs_ready", json!(ready));
    ctx.log(format!(
        "{} videos rendered; {ready} pairs ready for labelers",
        videos.len()
    ));
    Ok(())
}

fn dpo_search(ctx: &Ctx, s: &DpoSearch) -> Result<(), JobEnd> {
    use rand::{Rng, SeedableRng};
    let variant: Variant = s.variant.parse()?;
    let pairs = preferences(ctx, s.labels, None, s.min_agreement)?;
    let base = canonical(&s.base);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(s.seed);
    let (l0, l1) = (s.lr_min.ln(), s.lr_max.ln());
    let (k0, k1) = (s.lambda_min.max(1e-12).ln(), s.lambda_max.max(1e-12).ln());
    let regularized = variant == Variant::Regularized;
    let mut configs: Vec<(f64, f64, f64)> = (0..s.trials)
        .map(|_| {
            let lr = (rng.random::<f64>() * (l1 - l0) + l0).exp();
            let beta = rng.random::<f64>() * (s.beta_max - s.beta_min) + s.beta_min;
            let lambda = if regularized {
                (rng.random::<f64>() * (k1 - k0) + k0).exp()
            } else {
                0.0
            };
            (lr, beta, lambda)
        })
        .collect();
    let total = s.trials + if s.refine { 8 } else { 0 };
    let mut best: Option<(f64, usize, f64, f64, f64)> = None;
    let mut best_policy = None;
    let mut trial = 0usize;
    while trial < configs.len() {
        let (lr, beta, lambda) = configs[trial];
        let config = DpoConfig {
            variant,
            beta,
            lr,
            lambda,
            loss: s.loss,
            length_norm: s.length_norm,
            epochs: s.epochs,
            eval_episodes: s.eval_episodes,
            seed: s.seed,
            ..DpoConfig::default()
        };
        let frac = |e: usize| 0.85 * (trial as f64 + e as f64 / s.epochs as f64) / total as f64;
        let r = train_dpo(Path::new(&base), &pairs, &config, None, |e| {
            ctx.progress(
                frac(e.epoch),
                &format!("trial {}/{total}, epoch {}", trial + 1, e.epoch),
            )
        });
        let (policy, history, best_epoch) = stop(r, ctx.cancelled())?;
        // Scored by the kept epoch's return on the selection seeds (never by DPO loss).
        let score = history
            .iter()
            .find(|e| e.epoch == best_epoch)
            .and_then(|e| e.eval.as_ref().map(|v| v.mean_return))
            .unwrap_or(f64::NEG_INFINITY);
        ctx.point("trial_score", trial as f64 + 1.0, score);
        ctx.log(format!(
            "trial {}: lr {lr:.3e}, beta {beta:.3}, lambda {lambda:.3}: score {score:.3} (epoch {best_epoch})",
            trial + 1
        ));
        if best.is_none_or(|(b, ..)| score > b) {
            best = Some((score, trial, lr, beta, lambda));
            best_policy = Some(policy);
        }
        trial += 1;
        // After the coarse stage: a grid around the best so far.
        if trial == s.trials
            && s.refine
            && let Some((_, _, blr, bbeta, blambda)) = best
        {
            for dl in [-1.0, 0.0, 1.0] {
                for db_ in [-1.0, 0.0, 1.0] {
                    if dl == 0.0 && db_ == 0.0 {
                        continue;
                    }
                    let beta = (bbeta + db_ * s.beta_step).max(1e-3);
                    // With a KL anchor, the β step also scales λ, so λβ moves too.
                    let lambda = blambda * 2f64.powf(db_);
                    configs.push((blr * (1.0 + dl * s.lr_step), beta, lambda));
                }
            }
        }
    }
    let (score, at, lr, beta, lambda) =
        best.ok_or_else(|| JobEnd::Failed("no trial ran".into()))?;
    let policy = best_policy.ok_or_else(|| JobEnd::Failed("no trial ran".into()))?;
    ctx.summary(
        "best",
        json!({"trial": at + 1, "lr": lr, "beta": beta, "lambda": lambda, "score": score}),
    );
    ctx.log(format!(
        "best: trial {} (lr {lr:.3e}, beta {beta:.3}), score {score:.3}",
        at + 1
    ));
    let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
    ctx.artifact(
        "checkpoint",
        &out,
        Some(&pairs[0].chosen.env_id.to_string()),
        &format!(
            "DPO {} search best: lr {lr:.3e}, beta {beta:.3} of {base}",
            s.variant
        ),
    )?;
    if s.final_eval_episodes >= 2 {
        if ctx.progress(0.85, "evaluate").is_break() {
            return Err(JobEnd::Cancelled);
        }
        evaluate_against_base(
            ctx,
            &out,
            &base,
            s.final_eval_episodes,
            s.final_eval_seed,
            &format!(
                "DPO {} search job {} (lr {lr:.2e}, beta {beta:.2})",
                s.variant, ctx.id
            ),
        )?;
    }
    Ok(())
}

/// The paired-difference curve every active-learning job draws.
const AL_CURVE: &str = "paired difference vs base";
const AL_AXES: [&str; 2] = ["labelled pairs", "Δ return (95% CI)"];

/// One DPO run of an active-learning job from the base on `subset`, saved as `name`, evaluated
/// on the final seeds and paired with the base's evaluation there; reported as a point of the
/// strategy's curve, a results-table row and a summary row. Returns the result's path.
#[allow(clippy::too_many_arguments)]
fn active_run(
    ctx: &Ctx,
    a: &ActiveLearning,
    variant: Variant,
    base: &str,
    base_eval: &EvalSummary,
    subset: &[LoadedPair],
    strategy: Strategy,
    name: &str,
    progress: (usize, usize),
    table: &mut Vec<Value>,
) -> Result<PathBuf, JobEnd> {
    let config = DpoConfig {
        variant,
        beta: a.beta,
        lr: a.lr,
        epochs: a.epochs,
        eval_episodes: a.eval_episodes,
        seed: a.seed,
        ..DpoConfig::default()
    };
    let (run, runs) = progress;
    let n = subset.len();
    let r = train_dpo(Path::new(base), subset, &config, None, |e| {
        ctx.progress(
            (run as f64 + e.epoch as f64 / a.epochs as f64) / runs as f64,
            &format!("{strategy} {n}: epoch {}", e.epoch),
        )
    });
    let (policy, _, best_epoch) = stop(r, ctx.cancelled())?;
    let dir = save_checkpoint(ctx, name, |d| policy.save(d))?;
    let e = evaluate(
        &dir,
        a.final_eval_episodes,
        a.final_eval_seed,
        true,
        1.0,
        None,
    )?;
    let p = paired(&e, base_eval)?;
    ctx.curve_point(
        AL_CURVE,
        AL_AXES,
        &strategy.to_string(),
        [n as f64, p.mean_diff, p.ci95],
    );
    ctx.log(format!(
        "{strategy}, {n} pairs: {:.3} ± {:.3}, paired {:+.3} ± {:.3} ({}; kept epoch {best_epoch})",
        e.mean_return,
        e.ci95,
        p.mean_diff,
        p.ci95,
        if p.significant() {
            "the interval excludes zero"
        } else {
            "within noise"
        }
    ));
    ctx.evaluation(
        &format!("active learning job {}: {strategy}, {n} pairs", ctx.id),
        Some(base),
        &e,
    )?;
    table.push(json!({
        "strategy": strategy, "pairs": n, "mean_return": e.mean_return, "ci95": e.ci95,
        "paired": p, "best_epoch": best_epoch, "checkpoint": dir.display().to_string(),
    }));
    Ok(dir)
}

fn active_learning(ctx: &Ctx, a: &ActiveLearning) -> Result<(), JobEnd> {
    let variant: Variant = a.variant.parse()?;
    let base = canonical(&a.base);
    let base_policy = crate::policy::Policy::load(Path::new(&base))?;
    let stored = if a.mode == ActiveMode::Iterative && a.on_policy {
        Vec::new()
    } else {
        preferences(ctx, a.labels, None, None)?
    };
    // The base on the final seeds, once: every point is paired with it.
    let base_eval = evaluate(
        Path::new(&base),
        a.final_eval_episodes,
        a.final_eval_seed,
        true,
        1.0,
        None,
    )?;
    ctx.evaluation(&format!("base {base}"), None, &base_eval)?;
    ctx.summary("base_eval_return", json!(base_eval.mean_return));
    let mut table = Vec::new();
    match a.mode {
        ActiveMode::Sweep => sweep(
            ctx,
            a,
            variant,
            &base,
            &base_policy,
            &base_eval,
            &stored,
            &mut table,
        )?,
        ActiveMode::Iterative => iterate(
            ctx,
            a,
            variant,
            &base,
            &base_policy,
            &base_eval,
            stored,
            &mut table,
        )?,
    }
    ctx.summary(
        match a.mode {
            ActiveMode::Sweep => "sweep",
            ActiveMode::Iterative => "rounds",
        },
        json!(table),
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn sweep(
    ctx: &Ctx,
    a: &ActiveLearning,
    variant: Variant,
    base: &str,
    base_policy: &crate::policy::Policy,
    base_eval: &EvalSummary,
    pairs: &[LoadedPair],
    table: &mut Vec<Value>,
) -> Result<(), JobEnd> {
    let sizes: Vec<usize> = a
        .sizes
        .iter()
        .copied()
        .filter(|&s| s <= pairs.len())
        .collect();
    if sizes.len() < a.sizes.len() {
        ctx.log(format!(
            "only {} preference records: sizes above it are skipped",
            pairs.len()
        ));
    }
    if sizes.is_empty() {
        return Err(JobEnd::Failed(format!(
            "only {} preference records, fewer than the smallest size",
            pairs.len()
        )));
    }
    let runs = a.strategies.len() * sizes.len();
    let mut run = 0usize;
    for &strategy in &a.strategies {
        // Algorithm 1: every strategy starts from the same `seed_pairs` random pairs and
        // orders only the rest, by the base policy.
        let shuffled = select::shuffled(pairs.len(), a.seed);
        let start = a.seed_pairs.min(shuffled.len());
        let rest = select::rank(strategy, &shuffled[start..], pairs, base_policy)?;
        let order: Vec<usize> = shuffled[..start].iter().chain(&rest).copied().collect();
        for &size in &sizes {
            let subset: Vec<_> = order[..size].iter().map(|&i| pairs[i].clone()).collect();
            active_run(
                ctx,
                a,
                variant,
                base,
                base_eval,
                &subset,
                strategy,
                &format!("{strategy}-{size}"),
                (run, runs),
                table,
            )?;
            run += 1;
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn iterate(
    ctx: &Ctx,
    a: &ActiveLearning,
    variant: Variant,
    base: &str,
    base_policy: &crate::policy::Policy,
    base_eval: &EvalSummary,
    stored: Vec<LoadedPair>,
    table: &mut Vec<Value>,
) -> Result<(), JobEnd> {
    let env = base_policy.spec().id;
    // On-policy candidates: `pool` pairs per round from seeds 3,000,000 + round * pool, apart
    // from the selection (1,000,000..) and final (2,000,000..) seeds; the same for every
    // strategy in round 0, where all start from the base.
    let candidates = |policy: &crate::policy::Policy, path: &Path, round: usize| {
        let mut c = CandidateConfig::defaults(env, a.pool, 3_000_000 + (round * a.pool) as u64);
        c.temperature = a.temperature.unwrap_or(c.temperature);
        c.branch = a.branch;
        c.score = a.score;
        select::candidate_pairs(policy, path, &c, None)
    };
    if !a.on_policy && stored.len() < a.seed_pairs + a.batch {
        return Err(JobEnd::Failed(format!(
            "only {} preference records: iterative active learning needs seed_pairs + batch = {} at least",
            stored.len(),
            a.seed_pairs + a.batch
        )));
    }
    let runs = 1 + a.strategies.len() * a.rounds;
    // Round 0, once: the same random seed pairs (and so the same DPO run) for every strategy.
    let (pool0, order) = if a.on_policy {
        let c = candidates(base_policy, Path::new(base), 0)?;
        let n = c.len();
        (c, select::shuffled(n, a.seed))
    } else {
        let n = stored.len();
        (stored, select::shuffled(n, a.seed))
    };
    let seeds: Vec<LoadedPair> = order[..a.seed_pairs]
        .iter()
        .map(|&i| pool0[i].clone())
        .collect();
    let first = a.strategies[0];
    let seed_run = active_run(
        ctx,
        a,
        variant,
        base,
        base_eval,
        &seeds,
        first,
        "seed-pairs",
        (0, runs),
        table,
    )?;
    let seed_row = table.last().cloned().unwrap_or_default();
    let mut run = 1usize;
    for &strategy in &a.strategies {
        if strategy != first {
            // The seed-pairs run's point and row, on this strategy's curve too.
            let p = &seed_row["paired"];
            ctx.curve_point(
                AL_CURVE,
                AL_AXES,
                &strategy.to_string(),
                [
                    seeds.len() as f64,
                    p["mean_diff"].as_f64().unwrap_or(f64::NAN),
                    p["ci95"].as_f64().unwrap_or(f64::NAN),
                ],
            );
            let mut row = seed_row.clone();
            row["strategy"] = json!(strategy);
            table.push(row);
        }
        let mut pool_pairs = pool0.clone();
        let mut labelled = seeds.clone();
        // What is left to choose from (stored pools only; on-policy pools are replaced).
        let mut left: Vec<usize> = order[a.seed_pairs..].to_vec();
        let mut current_path = seed_run.clone();
        for round in 1..=a.rounds {
            let current = crate::policy::Policy::load(&current_path)?;
            if a.on_policy {
                pool_pairs = candidates(&current, &current_path, round)?;
                left = select::shuffled(pool_pairs.len(), a.seed + round as u64);
            }
            if left.is_empty() {
                ctx.log(format!(
                    "{strategy}: no unlabelled pairs left after {} labels; stopping",
                    labelled.len()
                ));
                break;
            }
            let ranked = select::rank(strategy, &left, &pool_pairs, &current)?;
            let take = a.batch.min(ranked.len());
            labelled.extend(ranked[..take].iter().map(|&i| pool_pairs[i].clone()));
            // Random's ranking is the pool's own order, so what is left keeps it.
            left = ranked[take..].to_vec();
            current_path = active_run(
                ctx,
                a,
                variant,
                base,
                base_eval,
                &labelled,
                strategy,
                &format!("{strategy}-r{round}"),
                (run, runs),
                table,
            )?;
            run += 1;
        }
    }
    Ok(())
}
