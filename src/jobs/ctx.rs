//! What a running job reports through ([`Ctx`]: progress, log lines, metrics, artifacts,
//! results-table rows) and how it ends short of succeeding ([`JobEnd`]), with the steps every
//! runner shares: its preferences, a checkpoint saved whole, an evaluation against its base.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::data::objects::Objects;
use crate::data::prefs::load_pairs;
use crate::learn::eval::{EvalConfig, EvalSummary, paired};
use crate::project::dataset::{Selection, Sources};
use crate::store::stats::LabelFilter;
use crate::store::{Store, jobs as db};

/// How a job ended, short of succeeding.
#[derive(Debug)]
pub enum JobEnd {
    Cancelled,
    /// The message the job's log and its row keep: the error with its whole cause chain.
    Failed(String),
}

impl JobEnd {
    pub fn failed(message: impl Into<String>) -> JobEnd {
        JobEnd::Failed(message.into())
    }
}

impl<E: std::error::Error> From<E> for JobEnd {
    fn from(e: E) -> Self {
        JobEnd::Failed(chain(&e))
    }
}

/// An error and its causes, `outer: cause: root`, each cause once (a message that already
/// quotes its source does not repeat it).
pub fn chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let s = c.to_string();
        if !out.contains(&s) {
            out.push_str(": ");
            out.push_str(&s);
        }
        cause = c.source();
    }
    out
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
    /// The attempt that runs the job: every write below is fenced by it.
    pub fence: db::Fence,
    /// This attempt's number and the most the job may have (a job whose worker's lease
    /// expired is claimed again).
    pub attempt: i64,
    pub max_attempts: i64,
    /// What the last attempt saved to resume from ([`Ctx::resume_state`]).
    resume: Option<String>,
    lease: std::time::Duration,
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
    /// For the attempt of `job` that claimed it; an attempt that has a state to resume from
    /// starts from the curves and numbers the last one reported (one that starts over, afresh).
    pub fn new(
        job: &db::JobRow,
        store: Store,
        objects: Objects,
        rt: tokio::runtime::Handle,
        cancel: std::sync::Arc<AtomicBool>,
    ) -> Ctx {
        let id = job.id;
        let dir = objects.root().join("jobs").join(id.to_string());
        let metrics = job
            .metrics
            .clone()
            .filter(|m| job.attempt > 1 && job.resume_object.is_some() && m.is_object())
            .unwrap_or_else(|| json!({"series": {}, "curves": {}, "summary": {}}));
        Ctx {
            id,
            fence: job.fence(),
            attempt: job.attempt,
            max_attempts: job.max_attempts,
            resume: job.resume_object.clone(),
            lease: db::lease(),
            store,
            objects,
            dir,
            rt,
            cancel,
            started: Instant::now(),
            inner: Mutex::new(Inner {
                progress: 0.0,
                stage: "starting".into(),
                metrics,
                last_write: None,
            }),
        }
    }

    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// A greedy evaluation of `checkpoint`, reused from the data dir's cache where this binary
    /// made it before on the same weights and seeds ([`super::eval_cache`]); logged either way.
    pub fn evaluate(&self, checkpoint: &Path, c: &EvalConfig) -> Result<EvalSummary, JobEnd> {
        let (s, reused) = super::eval_cache::evaluate_cached(self.objects.root(), checkpoint, c)?;
        if reused {
            self.log(format!(
                "the evaluation of {} over {} episodes (seeds {}..) is reused: the same weights, seeds and binary gave it before",
                checkpoint.display(),
                c.episodes,
                c.seed
            ));
        }
        Ok(s)
    }

    pub fn log(&self, line: impl Into<String>) {
        let line = line.into();
        tracing::info!(job = self.id, "{line}");
        match self
            .rt
            .block_on(db::log_held(&self.store.write, &self.fence, &line))
        {
            Ok(true) => {}
            Ok(false) => self.lost(),
            Err(e) => tracing::warn!(job = self.id, "job log: {e}"),
        }
    }

    /// This attempt no longer holds the job (another worker claimed it after the lease
    /// expired, or it ended): it stops, writing nothing more.
    fn lost(&self) {
        if !self.cancel.swap(true, Ordering::Relaxed) {
            tracing::warn!(
                job = self.id,
                attempt = self.attempt,
                "this attempt no longer holds the job (its lease expired); stopping"
            );
        }
    }

    /// The state the last attempt saved to resume from ([`Ctx::save_resume`]), when this is
    /// an attempt after the first and one was saved. A state that cannot be read is logged
    /// and the job starts over.
    pub fn resume_state(&self) -> Option<Vec<u8>> {
        let id = self.resume.as_deref()?;
        match self
            .rt
            .block_on(self.objects.fetch(id, "safetensors"))
            .map_err(|e| e.to_string())
            .and_then(|p| std::fs::read(&p).map_err(|e| format!("{}: {e}", p.display())))
        {
            Ok(b) => Some(b),
            Err(e) => {
                self.log(format!(
                    "the resume state {id} of the last attempt cannot be read ({e}); starting over"
                ));
                None
            }
        }
    }

    /// Saves `state` (a safetensors file) to the object store as what a later attempt resumes
    /// from, if this one's worker stops. Fenced: an attempt that lost the job stops.
    pub fn save_resume(&self, state: &[u8]) -> Result<(), JobEnd> {
        let id = self
            .objects
            .put(state, "safetensors")
            .map_err(|e| JobEnd::failed(format!("saving the resume state: {e}")))?;
        // The curves so far go with the state, in one write: an attempt that resumes from it
        // then has every point up to the saved epoch, whenever the last heartbeat was.
        let metrics = self.metrics();
        if self.db(db::set_resume(
            &self.store.write,
            &self.fence,
            &id,
            &metrics,
        ))? {
            Ok(())
        } else {
            self.lost();
            Err(JobEnd::Cancelled)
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
            // Every series goes up in x. An attempt that resumed may report again points its
            // last one reported (or, starting over, from the first): they replace those.
            while a.last().and_then(|p| p[0].as_f64()).is_some_and(|l| l >= x) {
                a.pop();
            }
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
                &self.fence,
                self.lease,
                p,
                &stage,
                eta,
                &metrics,
            )) {
                Ok(db::Hold::Held { cancel: true }) => self.cancel.store(true, Ordering::Relaxed),
                Ok(db::Hold::Held { cancel: false }) => {}
                Ok(db::Hold::Lost) => self.lost(),
                Err(e) => tracing::warn!(job = self.id, "job progress: {e}"),
            }
        }
        if self.cancelled() {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    }

    pub(super) fn db<F: std::future::Future>(&self, f: F) -> F::Output {
        self.rt.block_on(f)
    }

    pub(super) fn artifact(
        &self,
        kind: &str,
        path: &Path,
        env: Option<&str>,
        what: &str,
    ) -> Result<i64, JobEnd> {
        match self.db(db::add_artifact(
            &self.store.write,
            Some(&self.fence),
            kind,
            &path.display().to_string(),
            env,
            what,
        ))? {
            Some(id) => Ok(id),
            None => {
                self.lost();
                Err(JobEnd::Cancelled)
            }
        }
    }

    pub(super) fn evaluation(
        &self,
        name: &str,
        base: Option<&str>,
        e: &EvalSummary,
    ) -> Result<(), JobEnd> {
        match self.db(db::add_evaluation(
            &self.store.write,
            Some(&self.fence),
            name,
            base,
            e,
        ))? {
            Some(_) => Ok(()),
            None => {
                self.lost();
                Err(JobEnd::Cancelled)
            }
        }
    }
}

pub(super) fn canonical(p: &str) -> String {
    std::fs::canonicalize(p)
        .map(|p| p.display().to_string())
        .unwrap_or_else(|_| p.to_string())
}

pub(super) fn stop<T, E>(r: Result<T, E>, cancelled: bool) -> Result<T, JobEnd>
where
    E: std::error::Error,
{
    r.map_err(|e| {
        if cancelled {
            JobEnd::Cancelled
        } else {
            JobEnd::Failed(chain(&e))
        }
    })
}

/// Saves a checkpoint as `<job dir>/<name>` (`save` writes the files): into `<name>.tmp`,
/// then renamed, so the path never holds half a checkpoint. Returns the path.
pub(super) fn save_checkpoint(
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

/// Writes the selected labels to the job's `preferences.jsonl` (an artifact, naming the store's
/// trajectory objects by reference) and loads them.
pub(super) fn preferences(
    ctx: &Ctx,
    labels: Sources,
    labeler: Option<String>,
    min_agreement: Option<f64>,
    project: Option<&str>,
    upto: Option<i64>,
) -> Result<Vec<crate::data::prefs::LoadedPair>, JobEnd> {
    let project = match project {
        Some(name) => Some(ctx.db(crate::store::projects::named(&ctx.store.read, name))?),
        None => None,
    };
    let sel = Selection {
        sources: labels,
        filter: LabelFilter {
            labeler,
            since: None,
            until: None,
            project: project.as_ref().map(|p| p.id),
            pair: None,
            upto,
        },
        min_agreement,
        include_excluded: false,
    };
    let chosen = ctx.db(crate::project::dataset::select(&ctx.store.read, &sel))?;
    let (items, excluded) = (chosen.items, chosen.excluded);
    // What the exclusions left out, in the job's summary (`excluded`: counts per labeler and
    // the label ids) and its log.
    ctx.summary(
        "excluded",
        serde_json::to_value(&excluded).unwrap_or_default(),
    );
    if excluded.labels > 0 {
        let per: Vec<String> = excluded
            .by_labeler
            .iter()
            .map(|(l, n)| format!("{l}: {n}"))
            .collect();
        ctx.log(format!(
            "{} excluded labels left out ({}); label ids {:?}",
            excluded.labels,
            per.join(", "),
            excluded.label_ids
        ));
    }
    let prefs = ctx.dir.join("preferences.jsonl");
    let n = crate::project::dataset::write_refs(&ctx.objects, &items, &prefs)?;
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
    let of = project.map_or(String::new(), |p| format!(" of project {:?}", p.name));
    ctx.log(format!("{n} preference records{of} (labels: {which})"));
    let pairs = load_pairs(&prefs)?;
    // One env: a base policy cannot train on another env's trajectories.
    let mut envs: Vec<String> = pairs.iter().map(|p| p.chosen.env_id.to_string()).collect();
    envs.sort();
    envs.dedup();
    if envs.len() > 1 {
        return Err(JobEnd::Failed(format!(
            "the labels{of} hold pairs of several envs ({}); name a project of one env",
            envs.join(", ")
        )));
    }
    Ok(pairs)
}

/// The final evaluation of a result and of its base on the same fresh seeds (`seed..`, apart
/// from the selection seeds 1,000,000.. and from generate_pairs' start states), for the results
/// table with the paired difference. Fewer than 2 episodes: none. A parameter group of the
/// jobs that fine-tune a base (`final_eval_episodes`, `final_eval_seed`).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct FinalEval {
    #[serde(rename = "final_eval_episodes")]
    pub episodes: usize,
    #[serde(rename = "final_eval_seed")]
    pub seed: u64,
}

impl Default for FinalEval {
    fn default() -> Self {
        FinalEval {
            episodes: 500,
            seed: 2_000_000,
        }
    }
}

/// Evaluates a fine-tuned checkpoint and its base (deterministic, the same seeds `seed..`) for
/// the results table, with the paired difference; nothing with fewer than 2 episodes. Returns
/// the checkpoint's evaluation, where it made one.
pub(super) fn evaluate_against_base(
    ctx: &Ctx,
    out: &Path,
    base: &str,
    final_eval: &FinalEval,
    name: &str,
    kept_base: bool,
) -> Result<Option<EvalSummary>, JobEnd> {
    let (episodes, seed) = (final_eval.episodes, final_eval.seed);
    if episodes < 2 {
        return Ok(None);
    }
    if ctx.progress(0.85, "evaluate base").is_break() {
        return Err(JobEnd::Cancelled);
    }
    let base_eval = ctx.evaluate(Path::new(base), &EvalConfig::greedy(episodes, seed))?;
    // Kept epoch 0: the checkpoint holds the base's weights, and greedy episodes are
    // deterministic, so the base's evaluation is the checkpoint's (half the cost; on Humanoid
    // that is minutes).
    let tuned = if kept_base {
        ctx.log("the kept epoch is 0 (the base's weights): its evaluation is the base's");
        base_eval.clone()
    } else {
        let _ = ctx.progress(0.93, "evaluate");
        ctx.evaluate(out, &EvalConfig::greedy(episodes, seed))?
    };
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
    Ok(Some(tuned))
}

/// The fine-tuned checkpoint's evaluation (`tuned`) paired against another policy on the same
/// seeds (a loop's base, several rounds back): that policy is evaluated (or its evaluation
/// reused), and the summary's `paired_also` holds the difference.
pub(super) fn pair_also(
    ctx: &Ctx,
    tuned: &EvalSummary,
    other: &str,
    final_eval: &FinalEval,
) -> Result<(), JobEnd> {
    let other = canonical(other);
    let _ = ctx.progress(0.97, "evaluate the other policy");
    let o = ctx.evaluate(
        Path::new(&other),
        &EvalConfig::greedy(final_eval.episodes, final_eval.seed),
    )?;
    if let Ok(p) = paired(tuned, &o) {
        ctx.log(format!(
            "paired against {other}: {:+.3} ± {:.3} ({:+.2}%), wins {:.1}%",
            p.mean_diff,
            p.ci95,
            p.change_pct,
            100.0 * p.win_rate
        ));
        ctx.summary("paired_also", json!(p));
        ctx.summary("also_against", json!(other));
    }
    Ok(())
}

/// Writes the contact sheet of `posters` (object ids of each pair's a and b posters) to the
/// job's folder and lists it as an `image` artifact.
pub(super) fn contact_sheet(
    ctx: &Ctx,
    posters: &[(String, String)],
    what: &str,
    env: Option<&str>,
) -> Result<(), JobEnd> {
    if posters.is_empty() {
        return Ok(());
    }
    let mut paths = Vec::with_capacity(posters.len());
    for (a, b) in posters {
        paths.push((ctx.objects.local(a, "png")?, ctx.objects.local(b, "png")?));
    }
    let out = ctx.dir.join("contact-sheet.png");
    let shown = crate::render::sheet::write_contact_sheet(&paths, &out)?;
    let more = if shown < posters.len() {
        format!(" (the first {shown} of {})", posters.len())
    } else {
        String::new()
    };
    ctx.artifact(
        "image",
        &out,
        env,
        &format!(
            "contact sheet of {what}{more}: each pair's first frames, a left (blue), b right (orange)"
        ),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_job_keeps_the_cause_of_its_error() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let e = crate::data::minari::MinariError::Io {
            path: "ds/main_data.hdf5".into(),
            source: io,
        };
        let JobEnd::Failed(m) = JobEnd::from(e) else {
            panic!("not failed")
        };
        assert_eq!(m, "ds/main_data.hdf5: cannot read it: no such file");
        // A message that already quotes its source does not repeat it.
        let e = crate::rollout::RolloutError::from(crate::sim::SimError::UnknownEnv(
            "Hopper-v9".into(),
        ));
        let JobEnd::Failed(m) = JobEnd::from(e) else {
            panic!("not failed")
        };
        assert_eq!(m.matches("Hopper-v9").count(), 1, "{m}");
    }
}
