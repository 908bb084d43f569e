//! Jobs that make or measure a policy: DPO on the stored preferences, the paper's DPO search,
//! behaviour cloning, PPO, an evaluation. The algorithms live in [`crate::learn`]; these only
//! feed them, report, save and evaluate.

use std::path::Path;

use serde_json::json;

use super::ctx::{
    Ctx, JobEnd, canonical, evaluate_against_base, preferences, save_checkpoint, stop,
};
use super::spec::{DpoSearch, Evaluate, TrainBc, TrainDpo, TrainPpo, TrainSac};
use crate::learn::bc::train_bc;
use crate::learn::dpo::train_dpo;
use crate::learn::eval::{EvalConfig, evaluate};
use crate::learn::ppo::train_ppo;
use crate::learn::sac::{resume_dir, train_sac};
use crate::learn::search::search;
use crate::sim::EnvSpec;

pub(super) fn dpo(ctx: &Ctx, t: &TrainDpo) -> Result<(), JobEnd> {
    let pairs = preferences(
        ctx,
        t.labels,
        t.labeler.clone(),
        t.min_agreement,
        t.project.as_deref(),
    )?;
    // A registered model has no reward to evaluate with: the last epoch is kept, and the job
    // says that it was not evaluated.
    let model = pairs[0].chosen.env_id.model();
    let no_eval = crate::learn::dpo::DpoConfig {
        eval_episodes: 0,
        ..t.dpo.clone()
    };
    let config = if let Some(m) = model {
        ctx.log(format!(
            "{} is a registered model without a reward: no evaluation, the last epoch is kept",
            m.as_str()
        ));
        &no_eval
    } else {
        &t.dpo
    };
    let base = canonical(&t.base);
    let r = train_dpo(Path::new(&base), &pairs, config, None, |e| {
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
            0.8 * x / config.epochs as f64,
            &format!("epoch {}/{}", e.epoch, config.epochs),
        )
    });
    let (policy, _history, best) = stop(r, ctx.cancelled())?;
    let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
    ctx.summary("best_epoch", json!(best));
    ctx.artifact(
        "checkpoint",
        &out,
        Some(pairs[0].chosen.env_id.as_str()),
        &format!(
            "DPO {} (beta {}, lr {}) of {base}, best epoch {best}",
            config.variant, config.beta, config.lr
        ),
    )?;
    ctx.log(format!("checkpoint {} (best epoch {best})", out.display()));
    if model.is_some() {
        return Ok(());
    }
    evaluate_against_base(
        ctx,
        &out,
        &base,
        &t.final_eval,
        &format!("DPO {} job {}", config.variant, ctx.id),
        best == 0,
    )
}

pub(super) fn dpo_search(ctx: &Ctx, s: &DpoSearch) -> Result<(), JobEnd> {
    let pairs = preferences(ctx, s.labels, None, s.min_agreement, s.project.as_deref())?;
    let base = canonical(&s.base);
    let total = s.space.total();
    let epochs = s.epochs;
    let r = search(
        Path::new(&base),
        &pairs,
        &s.dpo(),
        &s.space,
        |trial, e| {
            ctx.progress(
                0.85 * (trial as f64 + e.epoch as f64 / epochs as f64) / total as f64,
                &format!("trial {}/{total}, epoch {}", trial + 1, e.epoch),
            )
        },
        |t| {
            ctx.point("trial_score", t.index as f64 + 1.0, t.score);
            ctx.log(format!(
                "trial {}: lr {:.3e}, beta {:.3}, lambda {:.3}: score {:.3} (epoch {})",
                t.index + 1,
                t.trial.lr,
                t.trial.beta,
                t.trial.lambda,
                t.score,
                t.epoch
            ));
        },
    );
    let (best, policy) = stop(r, ctx.cancelled())?;
    let (lr, beta, lambda) = (best.trial.lr, best.trial.beta, best.trial.lambda);
    ctx.summary(
        "best",
        json!({"trial": best.index + 1, "lr": lr, "beta": beta, "lambda": lambda, "score": best.score}),
    );
    ctx.log(format!(
        "best: trial {} (lr {lr:.3e}, beta {beta:.3}), score {:.3}",
        best.index + 1,
        best.score
    ));
    let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
    ctx.artifact(
        "checkpoint",
        &out,
        Some(pairs[0].chosen.env_id.as_str()),
        &format!(
            "DPO {} search best: lr {lr:.3e}, beta {beta:.3} of {base}",
            s.variant
        ),
    )?;
    evaluate_against_base(
        ctx,
        &out,
        &base,
        &s.final_eval,
        &format!(
            "DPO {} search job {} (lr {lr:.2e}, beta {beta:.2})",
            s.variant, ctx.id
        ),
        best.epoch == 0,
    )
}

pub(super) fn bc(ctx: &Ctx, b: &TrainBc) -> Result<(), JobEnd> {
    let demos = crate::data::trajectory::read_file(Path::new(&b.data))?;
    // The entry check of a job's data (values the network can use, a known env).
    for (i, t) in demos.iter().enumerate() {
        t.admit()
            .map_err(|e| JobEnd::Failed(format!("{}: trajectory {i}: {e}", b.data)))?;
    }
    let config = &b.bc;
    ctx.log(format!(
        "behaviour cloning on {} demonstrations from {}",
        demos.len(),
        b.data
    ));
    let r = train_bc(&demos, config, |e| {
        ctx.point("train_nll", e.epoch as f64, e.train_nll);
        if let Some(v) = e.val_nll {
            ctx.point("val_nll", e.epoch as f64, v);
        }
        ctx.progress(
            e.epoch as f64 / config.epochs as f64,
            &format!("epoch {}/{}", e.epoch, config.epochs),
        )
    });
    let (policy, _) = stop(r, ctx.cancelled())?;
    let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
    let env = demos.first().map(|t| t.env_id.to_string());
    ctx.artifact(
        "checkpoint",
        &out,
        env.as_deref(),
        &format!("BC ({}) on {}", config.arch, b.data),
    )?;
    ctx.log(format!("checkpoint {}", out.display()));
    Ok(())
}

pub(super) fn ppo(ctx: &Ctx, p: &TrainPpo) -> Result<(), JobEnd> {
    let (env, steps) = (p.env, p.ppo.steps);
    ctx.log(format!("PPO on {env} for {steps} steps"));
    let r = train_ppo(EnvSpec::new(env), &p.ppo, |u| {
        if let Some(r) = u.mean_episode_return {
            ctx.point("episode_return", u.steps as f64, r);
        }
        ctx.progress(u.steps as f64 / steps as f64, &format!("{} steps", u.steps))
    });
    let result = stop(r, ctx.cancelled())?;
    let returns = result.evaluate(p.eval_episodes, 0)?;
    let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
    ctx.summary("eval_return", json!(mean));
    ctx.log(format!(
        "deterministic evaluation over {} episodes: {mean:.3}",
        p.eval_episodes
    ));
    let policy = &result.policy;
    let out = save_checkpoint(ctx, "checkpoint", |d| policy.save(d))?;
    ctx.artifact(
        "checkpoint",
        &out,
        Some(env.as_str()),
        &format!(
            "PPO actor ({}), {steps} steps, seed {}",
            policy.config().arch,
            p.ppo.seed
        ),
    )?;
    ctx.log(format!("checkpoint {}", out.display()));
    Ok(())
}

pub(super) fn sac(ctx: &Ctx, t: &TrainSac) -> Result<(), JobEnd> {
    let runs = ctx.objects.root().join("runs");
    std::fs::create_dir_all(&runs)?;
    let out = runs.join(&t.run);
    // One job at a time per run: the lock goes with the process, however it ends.
    let _lock = lock_run(&runs.join(format!("{}.lock", t.run)))
        .map_err(|e| JobEnd::failed(format!("run {:?}: {e}", t.run)))?;
    let resume = resume_dir(&out).is_some();
    let steps = t.sac.total_steps;
    ctx.log(if resume {
        format!(
            "SAC on {}: resuming run {} ({})",
            t.env,
            t.run,
            out.display()
        )
    } else {
        format!("SAC on {}: new run {} ({})", t.env, t.run, out.display())
    });
    let r = train_sac(EnvSpec::new(t.env), &t.sac, &out, resume, |l| {
        if let Some(r) = l.mean_episode_return {
            ctx.point("episode_return", l.steps as f64, r);
        }
        if let Some(q) = l.q_loss {
            ctx.point("q_loss", l.steps as f64, q);
        }
        ctx.progress(
            0.95 * l.steps as f64 / steps as f64,
            &format!("{} steps ({:.0}/s)", l.steps, l.steps_per_second),
        )
    });
    let result = stop(r, ctx.cancelled())?;
    ctx.summary("steps", json!(result.steps));
    ctx.summary("resumed_from", json!(result.resumed_from));
    if let Some(r) = &result.rebuilt {
        ctx.summary("rebuilt", json!(r));
    }
    ctx.artifact(
        "checkpoint",
        &out,
        Some(t.env.as_str()),
        &format!("SAC actor, run {}, {} steps", t.run, result.steps),
    )?;
    if t.eval_episodes >= 2 {
        if ctx.progress(0.95, "evaluate").is_break() {
            return Err(JobEnd::Cancelled);
        }
        let e = evaluate(&out, &EvalConfig::greedy(t.eval_episodes, 1_000_000))?;
        ctx.evaluation(
            &format!("SAC run {} at {} steps", t.run, result.steps),
            None,
            &e,
        )?;
        ctx.summary("eval_return", json!(e.mean_return));
        ctx.log(format!(
            "evaluation over {} episodes (seeds 1000000..): {:.3} ± {:.3}, mean length {:.1}",
            e.episodes, e.mean_return, e.ci95, e.mean_length
        ));
    }
    Ok(())
}

pub(super) fn eval(ctx: &Ctx, e: &Evaluate) -> Result<(), JobEnd> {
    let _ = ctx.progress(0.0, "evaluate");
    let checkpoint = canonical(&e.checkpoint);
    let s = ctx.evaluate(
        Path::new(&checkpoint),
        &EvalConfig::greedy(e.episodes, e.seed),
    )?;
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

/// An exclusive `flock` on `path`, held while the returned file is open.
fn lock_run(path: &Path) -> Result<std::fs::File, String> {
    use std::os::fd::AsRawFd;
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(path)
        .map_err(|e| format!("cannot open {}: {e}", path.display()))?;
    // SAFETY: a valid open descriptor; flock only takes an advisory lock on it.
    let r = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if r != 0 {
        return Err("another job is training this run now".into());
    }
    Ok(f)
}
