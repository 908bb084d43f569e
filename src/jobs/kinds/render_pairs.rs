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

/// The longest a render job holds a pair (its claim ends sooner when the job's lease does).
const PAIR_CLAIM: std::time::Duration = std::time::Duration::from_secs(600);

/// Claims the oldest waiting pairs (half as many as this machine has threads: each renders its
/// two trajectories at once), renders them, records their videos, and goes on until `pairs`
/// are done or none waits. Render jobs on several workers share a backlog this way, and one
/// claimed again after its worker stopped renders only what is still missing.
fn render_pairs(ctx: &Ctx, r: &RenderPairs) -> Result<(), JobEnd> {
    let by = format!("{}:{}", ctx.id, ctx.attempt);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let tmp = tempfile::tempdir_in(ctx.objects.root().join("tmp"))?;
    let (mut posters, mut videos_made, mut ready) = (Vec::new(), 0usize, 0u64);
    while posters.len() < r.pairs {
        if ctx.cancelled() {
            return Err(JobEnd::Cancelled);
        }
        let want = (threads / 2).clamp(1, r.pairs - posters.len());
        let todo = ctx.db(catalog::claim_render(
            &ctx.store.write,
            &by,
            want,
            PAIR_CLAIM,
        ))?;
        if todo.is_empty() {
            break;
        }
        // Each trajectory once (repeats share them, and their pair's segment), with the steps
        // its pair shows (all of them: `[0, MAX)`).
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
        let done = posters.len() as f64;
        let (n, k_pairs) = (trajs.len(), todo.len() as f64);
        let out = tmp.path().join(todo[0].pair.to_string());
        let rendered = crate::render::job::render_all(
            &trajs,
            Some(&windows),
            &out,
            "t",
            RenderChoice::default(),
            threads,
            &|k| {
                let at = done + k_pairs * k as f64 / n as f64;
                let _ = ctx.progress(0.95 * at / r.pairs as f64, "render");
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
        ready += ctx.db(catalog::set_videos(&ctx.store.write, &videos))?;
        videos_made += videos.len();
        let poster = |t: i64| videos.iter().find(|v| v.0 == t).map(|v| v.2.clone());
        for u in &todo {
            if let (Some(a), Some(b)) = (poster(u.traj_a), poster(u.traj_b)) {
                posters.push((a, b));
            }
        }
        let _ = std::fs::remove_dir_all(&out);
    }
    if posters.is_empty() {
        ctx.log("no pair is waiting for videos");
        return Ok(());
    }
    contact_sheet(
        ctx,
        &posters,
        &format!("the {} pairs rendered", posters.len()),
        None,
    )?;
    ctx.summary("pairs_ready", json!(ready));
    ctx.log(format!(
        "{videos_made} videos rendered; {ready} pairs ready for labelers"
    ));
    Ok(())
}
