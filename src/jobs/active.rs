//! The active-learning job: DPO runs on growing label budgets, each paired with the base on the
//! same held-out seeds, as curves. The strategies and on-policy candidates live in
//! [`crate::learn::select`]; this file orders the runs and reports them.

use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use super::ctx::{Ctx, JobEnd, canonical, preferences, save_checkpoint, stop};
use super::spec::{ActiveLearning, ActiveMode};
use crate::data::prefs::LoadedPair;
use crate::learn::dpo::train_dpo;
use crate::learn::eval::{EvalConfig, EvalSummary, evaluate, paired};
use crate::learn::select::{self, CandidateConfig, Strategy};
use crate::policy::Policy;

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
    let config = a.dpo();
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

pub(super) fn active_learning(ctx: &Ctx, a: &ActiveLearning) -> Result<(), JobEnd> {
    let base = canonical(&a.base);
    let base_policy = Policy::load(Path::new(&base))?;
    let stored = if a.mode == ActiveMode::Iterative && a.on_policy {
        Vec::new()
    } else {
        preferences(ctx, a.labels, None, None, None)?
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
        let shuffled = select::shuffled(pairs.len(), a.seed);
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
