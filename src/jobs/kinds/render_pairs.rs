//! `render_pairs`: the videos of the oldest stored pairs that want human labels and have none
//! yet, rendered ahead of the labelers (the server queues one whenever few pairs are ready).

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::jobs::ctx::contact_sheet;
use crate::jobs::limits::{Machine, range};
use crate::jobs::{Ctx, Job, JobEnd, JobError};
use crate::render::job::RenderChoice;
use crate::store::catalog;

/// Renders the oldest pairs that want human labels and have no videos yet.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct RenderPairs {
    pub pairs: usize,
}

impl Default for RenderPairs {
    fn default() -> Self {
        RenderPairs { pairs: 20 }
    }
}

impl Job for RenderPairs {
    const KIND: &'static str = "render_pairs";

    fn check(&self, _: &Machine) -> Result<(), JobError> {
        range("pairs", self.pairs, 1, 10_000)
    }

    fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
        render_pairs(ctx, self)
    }
}

fn render_pairs(ctx: &Ctx, r: &RenderPairs) -> Result<(), JobEnd> {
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
