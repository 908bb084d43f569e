//! `active_learning`: the paper's active learning, DPO runs on growing label budgets, each
//! paired with the base on the same held-out seeds, as curves. The strategies and on-policy
//! candidates live in [`crate::learn::select`]; this file orders the runs and reports them.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::data::prefs::{LoadedPair, Score};
use crate::jobs::check::{checkpoint_dir, checkpoint_env, exists, gaussian};
use crate::jobs::ctx::{FinalEval, canonical, preferences, save_checkpoint, stop};
use crate::jobs::limits::{
    Estimate, MAX_BATCH, MAX_EPISODES, MAX_EPOCHS, MAX_PAIRS, MAX_ROUNDS, Machine, range,
};
use crate::jobs::{Ctx, Job, JobEnd, JobError};
use crate::learn::dpo::{DpoConfig, DpoView, train_dpo};
use crate::learn::eval::{EvalConfig, EvalSummary, evaluate, paired};
use crate::learn::select::{self, CandidateConfig, Strategy};
use crate::policy::Policy;
use crate::project::dataset::Sources;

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
/// pairs each strategy picks next ([`Strategy`]), DPO trained on each. `iterative`: the same
/// start, then `rounds` rounds that re-select by the current policy (see [`ActiveMode`]).
/// Every result is evaluated paired with the base on the same held-out seeds
/// (`final_eval_seed..`), as a curve of the paired difference (with its 95% CI) against the
/// label budget.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct ActiveLearning {
    pub base: String,
    pub mode: ActiveMode,
    /// `sweep`: the dataset sizes.
    pub sizes: Vec<usize>,
    /// Random pairs every strategy starts from (the paper's 5).
    pub seed_pairs: usize,
    pub strategies: Vec<Strategy>,
    /// `iterative`: rounds after the seed pairs.
    pub rounds: usize,
    /// `iterative`: pairs added per round.
    pub batch: usize,
    /// `iterative`: candidates are fresh pairs from the current policy each round (synthetic
    /// labels by `score`) instead of the stored labelled pairs.
    pub on_policy: bool,
    /// `on_policy`: candidate pairs rolled out per round.
    pub pool: usize,
    /// `on_policy`: the pairs' noise scale (default: the paper's for the env, 1.25 Pusher,
    /// 0.33 Humanoid).
    pub temperature: Option<f32>,
    /// `on_policy`: a branch window (`rollout --group 2`'s default, 1 step); `null` samples
    /// whole episodes.
    pub branch: Option<usize>,
    /// `on_policy`: what the synthetic labels compare.
    pub score: Score,
    /// Synthetic by default: a sweep needs the largest size's labels.
    pub labels: Sources,
    /// Each run's DPO settings ([`DPO`]): `variant`, `beta`, `lr`, `epochs`, `dpo_batch`
    /// (`train_dpo`'s `batch`: pairs per optimizer step; `batch` here is the pairs added per
    /// round), `max_grad_norm`, `eval_episodes` (per epoch, on the selection seeds: they pick
    /// each run's kept epoch; fewer than a single DPO job's, as a job makes many runs) and
    /// `seed` (also the pool orders'); the rest are `DpoConfig`'s defaults.
    #[serde(flatten, with = "dpo_params")]
    pub dpo: DpoConfig,
    /// The evaluation of each run's result and of the base, on the same seeds.
    pub final_eval_episodes: usize,
    pub final_eval_seed: u64,
}

impl Default for ActiveLearning {
    fn default() -> Self {
        ActiveLearning {
            base: String::new(),
            mode: ActiveMode::Sweep,
            sizes: vec![5, 10, 25, 50, 100],
            seed_pairs: 5,
            strategies: vec![Strategy::Random, Strategy::Gap, Strategy::Uncertainty],
            rounds: 4,
            batch: 25,
            on_policy: false,
            pool: 200,
            temperature: None,
            branch: Some(crate::rollout::DEFAULT_BRANCH_WINDOW),
            score: Score::Return,
            labels: Sources::Synthetic,
            dpo: (DPO.defaults)(),
            final_eval_episodes: 200,
            final_eval_seed: FinalEval::default().seed,
        }
    }
}

/// The `DpoConfig` fields an active-learning job takes, `batch` as `dpo_batch`.
pub const DPO: DpoView = DpoView {
    fields: &[
        ("variant", "variant"),
        ("beta", "beta"),
        ("lr", "lr"),
        ("epochs", "epochs"),
        ("dpo_batch", "batch"),
        ("max_grad_norm", "max_grad_norm"),
        ("eval_episodes", "eval_episodes"),
        ("seed", "seed"),
    ],
    defaults: || DpoConfig {
        eval_episodes: 100,
        ..DpoConfig::default()
    },
};

crate::learn::dpo::dpo_view_serde!(dpo_params, DPO);

impl Job for ActiveLearning {
    const KIND: &'static str = "active_learning";

    fn check(&self, m: &Machine) -> Result<(), JobError> {
        let a = self;
        checkpoint_dir("base checkpoint", Path::new(&a.base))?;
        for &size in &a.sizes {
            range("sizes", size, 1, MAX_PAIRS)?;
        }
        range("seed_pairs", a.seed_pairs, 0, MAX_PAIRS)?;
        range("rounds", a.rounds, 1, MAX_ROUNDS)?;
        range("batch", a.batch, 1, MAX_PAIRS)?;
        range("pool", a.pool, 1, MAX_PAIRS)?;
        range("epochs", a.dpo.epochs, 1, MAX_EPOCHS)?;
        range("dpo_batch", a.dpo.batch, 1, MAX_BATCH)?;
        range("eval_episodes", a.dpo.eval_episodes, 0, MAX_EPISODES)?;
        range(
            "final_eval_episodes",
            a.final_eval_episodes,
            2,
            MAX_EPISODES,
        )?;
        if a.on_policy
            && let Some(env) = checkpoint_env(&a.base)
        {
            Estimate::pairs(env, a.pool, false)
                .fits(&format!("an on-policy pool of {} pairs", a.pool), m)?;
        }
        exists("base checkpoint", &a.base)?;
        gaussian("base checkpoint", &a.base)?;
        a.dpo.validate()?;
        if a.strategies.is_empty() {
            return Err(JobError::refused(
                "strategies must name at least one of random, gap, uncertainty",
            ));
        }
        match a.mode {
            ActiveMode::Sweep => {
                if a.sizes.is_empty() || a.sizes.contains(&0) {
                    return Err(JobError::refused(
                        "sizes must be a non-empty list of positive dataset sizes",
                    ));
                }
            }
            ActiveMode::Iterative => {
                if a.rounds == 0 || a.batch == 0 || a.seed_pairs < 2 {
                    return Err(JobError::refused(format!(
                        "iterative active learning needs rounds >= 1, batch >= 1 and seed_pairs >= 2 (rounds {}, batch {}, seed_pairs {})",
                        a.rounds, a.batch, a.seed_pairs
                    )));
                }
                if a.on_policy && a.pool < a.batch.max(a.seed_pairs) {
                    return Err(JobError::refused(format!(
                        "pool ({}) must hold at least batch ({}) and seed_pairs ({}) candidates",
                        a.pool, a.batch, a.seed_pairs
                    )));
                }
                if let Some(t) = a.temperature
                    && !(t > 0.0 && t.is_finite())
                {
                    return Err(JobError::refused(format!(
                        "temperature must be > 0, got {t}"
                    )));
                }
                if a.branch == Some(0) {
                    return Err(JobError::refused(
                        "branch must be at least 1 step (or null)",
                    ));
                }
            }
        }
        Ok(())
    }

    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
        active_learning(ctx, self)
    }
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
    base: &str,
    base_eval: &EvalSummary,
    subset: &[LoadedPair],
    strategy: Strategy,
    name: &str,
    progress: (usize, usize),
    table: &mut Vec<Value>,
) -> Result<PathBuf, JobEnd> {
    let config = &a.dpo;
    let (run, runs) = progress;
    let n = subset.len();
    let r = train_dpo(Path::new(base), subset, config, None, |e| {
        ctx.progress(
            (run as f64 + e.epoch as f64 / a.dpo.epochs as f64) / runs as f64,
            &format!("{strategy} {n}: epoch {}", e.epoch),
        )
    });
    let (policy, _, best_epoch) = stop(r, ctx.cancelled())?;
    let dir = save_checkpoint(ctx, name, |d| policy.save(d))?;
    let e = evaluate(
        &dir,
        &EvalConfig::greedy(a.final_eval_episodes, a.final_eval_seed),
    )?;
    let p = paired(&e, base_eval).map_err(JobEnd::Failed)?;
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
    let base = canonical(&a.base);
    let base_policy = Policy::load(Path::new(&base))?;
    let stored = if a.mode == ActiveMode::Iterative && a.on_policy {
        Vec::new()
    } else {
        preferences(ctx, a.labels, None, None, None, None)?
    };
    // The base on the final seeds, once: every point is paired with it.
    let base_eval = ctx.evaluate(
        Path::new(&base),
        &EvalConfig::greedy(a.final_eval_episodes, a.final_eval_seed),
    )?;
    ctx.evaluation(&format!("base {base}"), None, &base_eval)?;
    ctx.summary("base_eval_return", json!(base_eval.mean_return));
    let mut table = Vec::new();
    match a.mode {
        ActiveMode::Sweep => sweep(ctx, a, &base, &base_policy, &base_eval, &stored, &mut table)?,
        ActiveMode::Iterative => {
            iterate(ctx, a, &base, &base_policy, &base_eval, stored, &mut table)?
        }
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
    base: &str,
    base_policy: &Policy,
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
        return Err(JobEnd::failed(format!(
            "only {} preference records, fewer than the smallest size",
            pairs.len()
        )));
    }
    let runs = a.strategies.len() * sizes.len();
    let mut run = 0usize;
    for &strategy in &a.strategies {
        // Algorithm 1: every strategy starts from the same `seed_pairs` random pairs and
        // orders only the rest, by the base policy.
        let shuffled = select::shuffled(pairs.len(), a.dpo.seed);
        let start = a.seed_pairs.min(shuffled.len());
        let rest = select::rank(strategy, &shuffled[start..], pairs, base_policy)?;
        let order: Vec<usize> = shuffled[..start].iter().chain(&rest).copied().collect();
        for &size in &sizes {
            let subset: Vec<_> = order[..size].iter().map(|&i| pairs[i].clone()).collect();
            active_run(
                ctx,
                a,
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
    base: &str,
    base_policy: &Policy,
    base_eval: &EvalSummary,
    stored: Vec<LoadedPair>,
    table: &mut Vec<Value>,
) -> Result<(), JobEnd> {
    let env = base_policy.spec().id;
    // On-policy candidates: `pool` pairs per round from seeds 3,000,000 + round * pool, apart
    // from the selection (1,000,000..) and final (2,000,000..) seeds; the same for every
    // strategy in round 0, where all start from the base.
    let candidates = |policy: &Policy, path: &Path, round: usize| {
        let mut c = CandidateConfig::defaults(env, a.pool, 3_000_000 + (round * a.pool) as u64);
        c.temperature = a.temperature.unwrap_or(c.temperature);
        c.branch = a.branch;
        c.score = a.score;
        select::candidate_pairs(policy, path, &c, None)
    };
    if !a.on_policy && stored.len() < a.seed_pairs + a.batch {
        return Err(JobEnd::failed(format!(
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
        (c, select::shuffled(n, a.dpo.seed))
    } else {
        let n = stored.len();
        (stored, select::shuffled(n, a.dpo.seed))
    };
    let seeds: Vec<LoadedPair> = order[..a.seed_pairs]
        .iter()
        .map(|&i| pool0[i].clone())
        .collect();
    let first = a.strategies[0];
    let seed_run = active_run(
        ctx,
        a,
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
            let current = Policy::load(&current_path)?;
            if a.on_policy {
                pool_pairs = candidates(&current, &current_path, round)?;
                left = select::shuffled(pool_pairs.len(), a.dpo.seed + round as u64);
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
