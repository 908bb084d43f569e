//! Jobs that bring trajectories in: pairs rolled out and stored (rendered or not), the videos
//! of stored pairs rendered ahead of the labelers, a Minari dataset imported.

use std::path::Path;

use serde_json::json;

use super::ctx::{Ctx, JobEnd};
use super::spec::{GeneratePairs, ImportMinari, RenderPairs};
use crate::project::ingest::{AddPairs, PairFilter, prepare};
use crate::render::job::RenderChoice;
use crate::rollout::{RolloutConfig, rollout_to_file};
use crate::sim::EnvSpec;
use crate::store::catalog;

pub(super) fn generate_pairs(ctx: &Ctx, g: &GeneratePairs) -> Result<(), JobEnd> {
    let env = g.env;
    let project = ctx.db(crate::store::projects::named(
        &ctx.store.read,
        g.project
            .as_deref()
            .unwrap_or(crate::store::projects::DEFAULT),
    ))?;
    if let Some(e) = project.env_id.as_deref().filter(|e| *e != env.as_str()) {
        return Err(JobEnd::Failed(format!(
            "project {:?} is for {e}, not {env}",
            project.name
        )));
    }
    let episodes = 2 * g.pairs;
    let file = ctx.dir.join("pairs.parquet");
    let config = RolloutConfig {
        spec: EnvSpec::new(env),
        policy: g.policy.clone(),
        episodes,
        seed: g.seed,
        threads: None,
        temperature: g.temperature,
        deterministic: false,
        group: 2,
        branch: g.branch,
        branch_before_end: g.branch_before_end,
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
        labels_per_pair: g.labels_per_pair.unwrap_or(project.labels_per_pair as u32),
        render: g.render,
        render_choice: RenderChoice::default(),
        threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        gold_fraction: g.gold_fraction,
        repeat_fraction: g.repeat_fraction,
        seed: g.seed,
        score: g.score,
        segment: g.segment_spec(),
        project_id: project.id,
        project_env: project.env_id.clone(),
        filter: PairFilter {
            only_terminated: g.only_terminated,
            max_pairs: None,
        },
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
        Some(env.as_str()),
        &format!("{} pairs from {}", g.pairs, g.policy),
    )?;
    if g.render {
        let posters: Vec<(String, String)> = batch
            .pairs
            .iter()
            .filter_map(|p| {
                let poster = |i: usize| batch.trajectories[i].video.as_ref().map(|v| v.1.clone());
                Some((poster(p.a)?, poster(p.b)?))
            })
            .collect();
        contact_sheet(
            ctx,
            &posters,
            &format!("batch {}", added.batch),
            Some(env.as_str()),
        )?;
    }
    ctx.summary("batch", json!(added.batch));
    ctx.summary("pairs", json!(added.pairs.len()));
    ctx.summary("repeats", json!(added.repeats.len()));
    if g.only_terminated {
        ctx.summary("not_added", json!(batch.not_added));
    }
    ctx.summary("mean_return", json!(s.mean_return));
    ctx.log(format!(
        "batch {}: {} pairs ({} repeats{}){}",
        added.batch,
        added.pairs.len(),
        added.repeats.len(),
        if g.only_terminated {
            format!(
                "; {} of {} rolled out not added: no trajectory terminated",
                batch.not_added, g.pairs
            )
        } else {
            String::new()
        },
        if g.render {
            ", rendered"
        } else {
            ", not rendered (synthetic labels only)"
        }
    ));
    Ok(())
}

/// Writes the contact sheet of `posters` (object ids of each pair's a and b posters) to the
/// job's folder and lists it as an `image` artifact.
fn contact_sheet(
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
        paths.push((ctx.objects.path(a, "png")?, ctx.objects.path(b, "png")?));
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

pub(super) fn minari(ctx: &Ctx, m: &ImportMinari) -> Result<(), JobEnd> {
    let out = ctx.dir.join("trajectories.parquet");
    let s = crate::data::minari::import_to_file(Path::new(&m.dataset), &out, |done, total| {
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

pub(super) fn render_pairs(ctx: &Ctx, r: &RenderPairs) -> Result<(), JobEnd> {
    let todo = ctx.db(catalog::unrendered(&ctx.store.read, r.pairs as i64))?;
    if todo.is_empty() {
        ctx.log("no pair is waiting for videos");
        return Ok(());
    }
    // Each trajectory once (repeats share them, and their pair's segment), with the steps its
    // pair shows (all of them: `[0, MAX)`).
    let mut ids: Vec<(i64, String)> = Vec::new();
    let mut windows: Vec<[usize; 2]> = Vec::new();
    for u in &todo {
        let window = match (u.segment_start, u.segment_end) {
            (Some(s), Some(e)) => [s as usize, e as usize],
            _ => [0, usize::MAX],
        };
        for (t, o) in [(u.traj_a, &u.object_a), (u.traj_b, &u.object_b)] {
            if !ids.iter().any(|(x, _)| *x == t) {
                ids.push((t, o.clone()));
                windows.push(window);
            }
        }
    }
    let mut trajs = Vec::with_capacity(ids.len());
    for (_, o) in &ids {
        trajs.push(ctx.objects.read_trajectory(o)?);
    }
    let tmp = tempfile::tempdir_in(ctx.objects.root().join("tmp"))?;
    let n = trajs.len();
    let rendered = crate::render::job::render_all(
        &trajs,
        Some(&windows),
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
    let poster_of = |t: i64| videos.iter().find(|v| v.0 == t).map(|v| v.2.clone());
    let posters: Vec<(String, String)> = todo
        .iter()
        .filter_map(|u| Some((poster_of(u.traj_a)?, poster_of(u.traj_b)?)))
        .collect();
    contact_sheet(
        ctx,
        &posters,
        &format!("the {} pairs rendered", todo.len()),
        None,
    )?;
    ctx.summary("pairs_ready", json!(ready));
    ctx.log(format!(
        "{} videos rendered; {ready} pairs ready for labelers",
        videos.len()
    ));
    Ok(())
}
