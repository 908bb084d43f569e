//! The server's subcommands: `serve`, `worker`, `project`, `pairs add`, `labeler`, `token`. Their flags
//! are layered into typed config by [`pairlab::web::config`]; each calls into `app`, `jobs`,
//! `project` or `store`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};

use pairlab::app::{self, Application, Backends};
use pairlab::data::prefs::Score;
use pairlab::project::ingest::{AddPairs, PairFilter, prepare};
use pairlab::render::job::RenderChoice;
use pairlab::render::{Camera, Preset};
use pairlab::store::auth::{self, Role};
use pairlab::store::projects;
use pairlab::store::writer::WriterConfig;
use pairlab::store::{Store, catalog};
use pairlab::web::config::{Project, ServeArgs};

#[derive(Subcommand, Debug)]
pub enum PairsCmd {
    /// Add the pairs of a `rollout --group 2` file to the project: store the trajectories,
    /// render their videos, record pairs, synthetic labels, gold pairs and repeats.
    Add(AddPairsArgs),
    /// Order the project's labeling queue by what a policy would learn most from: every pair
    /// that still wants labels gets a priority, and labelers are given the highest first
    /// (pairs added later wait behind them until the next scoring).
    Score {
        #[command(flatten)]
        project: Project,
        /// uncertainty (the policy's least sure pairs first; needs --policy), gap (largest
        /// return gap first) or random.
        #[arg(long)]
        strategy: pairlab::learn::select::Strategy,
        /// The policy checkpoint to score with (the project's current policy).
        #[arg(long)]
        policy: Option<PathBuf>,
        /// The project whose queue is ordered.
        #[arg(long = "project", value_name = "NAME", default_value = projects::DEFAULT)]
        in_project: String,
        /// Seed of the random order.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// `pairs add`'s flags.
#[derive(Args, Debug)]
pub struct AddPairsArgs {
    #[command(flatten)]
    project: Project,
    /// The trajectory file (lines 2k, 2k+1 are a pair from one start state).
    #[arg(long)]
    trajectories: PathBuf,
    /// Human labels wanted per pair (redundancy; default: the project's, 1 unless set).
    #[arg(long)]
    labels_per_pair: Option<u32>,
    /// Share of pairs, by the largest return gap, marked gold (labeler checks).
    #[arg(long, default_value_t = 0.1)]
    gold_fraction: f64,
    /// Share of pairs also added as a repeat, for self-consistency.
    #[arg(long, default_value_t = 0.05)]
    repeat_fraction: f64,
    /// Do not render (such pairs are not shown to labelers; synthetic labels still work).
    #[arg(long)]
    no_render: bool,
    #[arg(long)]
    camera: Option<Camera>,
    #[arg(long)]
    preset: Option<Preset>,
    /// What the stored synthetic labels compare: return (the paper's) or task (the return
    /// without the injected noise's own control cost).
    #[arg(long, default_value = "return")]
    score: Score,
    /// Segment labeling: show each pair as clips of this many steps, one window of the
    /// same steps from both trajectories (the synthetic label compares those steps' rewards;
    /// DPO counts only those steps). Default: whole episodes.
    #[arg(long, value_name = "STEPS")]
    segment: Option<usize>,
    /// The segment's first step (moved back where the window would not fit the shorter
    /// trajectory). Default: drawn per pair, seeded by --seed (a branch pair's: its branch step).
    #[arg(long, value_name = "STEP", requires = "segment")]
    segment_start: Option<usize>,
    /// Show each branch pair as a clip of its noise window and TAIL steps after it (a
    /// segment of the window's length plus TAIL, from the branch): the pair kind for people,
    /// with `rollout --visible`. Without TAIL: the env's (Pusher 20, Humanoid 80).
    #[arg(long, value_name = "TAIL", num_args = 0..=1, conflicts_with = "segment")]
    branch_clip: Option<Option<usize>>,
    /// Add only the pairs in which a trajectory terminated before the time limit (a
    /// Humanoid that fell); with `rollout --branch-before-end`, the pairs at the base's
    /// failures. The others are not stored or rendered.
    #[arg(long)]
    only_terminated: bool,
    /// Add at most this many pairs: the file's first that pass --only-terminated.
    #[arg(long, value_name = "N")]
    max_pairs: Option<usize>,
    /// The project the pairs join (`pairlab project add`); its env must be theirs.
    #[arg(long = "project", value_name = "NAME", default_value = projects::DEFAULT)]
    in_project: String,
    /// Video size in pixels (default: the preset's, 480x480).
    #[arg(long)]
    width: Option<u32>,
    #[arg(long)]
    height: Option<u32>,
    #[arg(long)]
    threads: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Subcommand, Debug)]
pub enum LabelerCmd {
    /// Create a labeler and print their invite link.
    Add {
        #[command(flatten)]
        project: Project,
        name: String,
        #[command(flatten)]
        invite: InviteArgs,
        /// The project whose pairs they label.
        #[arg(long = "project", value_name = "NAME", default_value = projects::DEFAULT)]
        in_project: String,
    },
    /// Disable a labeler: their sessions end, their next request fails, their invite stops
    /// working (until `labeler invite` makes a new one).
    Disable {
        #[command(flatten)]
        project: Project,
        name: String,
        /// What becomes of their labels: keep (they stay in exports and jobs) or exclude (a
        /// labeler exclusion, reason `disabled`; `pairlab labels excluded`).
        #[arg(long, default_value = "keep")]
        labels: pairlab::store::exclusions::DisabledLabels,
    },
    /// A new invite link for a labeler (the old one stops working; a disabled labeler is
    /// enabled again).
    Invite {
        #[command(flatten)]
        project: Project,
        name: String,
        #[command(flatten)]
        invite: InviteArgs,
    },
}

/// How an invite link is made and printed.
#[derive(Args, Debug)]
pub struct InviteArgs {
    /// The server's public URL, to print a whole link.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    base_url: String,
    /// Hours the invite link works.
    #[arg(long, default_value_t = 168)]
    invite_hours: u64,
}

impl InviteArgs {
    fn ttl_ms(&self) -> anyhow::Result<i64> {
        hours_ms("--invite-hours", self.invite_hours, 8760)
    }

    fn link(&self, invite: &str) -> String {
        format!("{}/join/{invite}", self.base_url.trim_end_matches('/'))
    }
}

#[derive(Subcommand, Debug)]
pub enum ProjectCmd {
    /// Create a project (a labeling campaign): its env, the question its labelers see and
    /// longer instructions shown on their first visit and on the `i` key.
    Add {
        #[command(flatten)]
        project: Project,
        name: String,
        /// The env every batch of the project holds (`pairlab envs`).
        #[arg(long)]
        env: pairlab::sim::EnvId,
        /// What the labeling page asks (default: "Which robot does the task better? Watch
        /// both.").
        #[arg(long)]
        question: Option<String>,
        /// A text file of instructions (plain text; blank lines split paragraphs).
        #[arg(long)]
        instructions: Option<PathBuf>,
        /// Human labels wanted per pair of its batches (0 to 100), unless `pairs add` says.
        #[arg(long, default_value_t = 1)]
        labels_per_pair: u32,
    },
    /// Add an example clip of good or bad behaviour to a project's instructions: line INDEX of
    /// a trajectory file, rendered as labeling clips are.
    Example {
        #[command(flatten)]
        project: Project,
        name: String,
        #[arg(long)]
        kind: projects::ExampleKind,
        #[arg(long)]
        trajectories: PathBuf,
        #[arg(long, default_value_t = 0)]
        index: usize,
        /// What the clip shows.
        #[arg(long, default_value = "")]
        caption: String,
    },
    /// Change a project's question, instructions or labels per pair (its env stays: its
    /// batches hold it). Labels per pair applies to the batches added from now on.
    Edit {
        #[command(flatten)]
        project: Project,
        name: String,
        #[arg(long)]
        question: Option<String>,
        /// A text file of instructions (plain text; blank lines split paragraphs).
        #[arg(long)]
        instructions: Option<PathBuf>,
        #[arg(long)]
        labels_per_pair: Option<u32>,
    },
    /// List the projects with their counts.
    List {
        #[command(flatten)]
        project: Project,
    },
}

#[derive(Subcommand)]
pub enum ModelsCmd {
    /// Register a MuJoCo model (MJCF) in the data dir: its trajectories can then be rendered,
    /// labeled, exported and trained on, and `rollout --data DIR --env NAME` rolls it out.
    Add {
        #[command(flatten)]
        project: Project,
        /// The name trajectories give as their `env_id`.
        name: String,
        /// The MJCF file; meshes and textures it references are compiled into the stored model.
        file: PathBuf,
        #[command(flatten)]
        options: ModelOptions,
    },
    /// Compile a staged model under the limits its parent set (run by `models add` and the
    /// server, never by hand).
    #[command(hide = true)]
    CompileChild {
        /// The staging directory: `source.xml` in, `model.mjb` out.
        #[arg(long)]
        dir: PathBuf,
        /// The MJCF file of a command-line model (compiled where it lies).
        #[arg(long)]
        file: Option<PathBuf>,
    },
    /// List the models: Gymnasium's (built in) and the data dir's.
    List {
        #[command(flatten)]
        project: Project,
        /// One JSON object per line.
        #[arg(long)]
        json: bool,
    },
}

/// How pairlab's own rollouts of a registered model run.
#[derive(clap::Args)]
pub struct ModelOptions {
    /// MuJoCo steps per env step.
    #[arg(long, default_value_t = pairlab::sim::models::ModelMeta::default().frame_skip)]
    frame_skip: usize,
    /// Env steps per episode (the time limit; a model has no end condition of its own).
    #[arg(long, default_value_t = pairlab::sim::models::ModelMeta::default().max_steps)]
    max_steps: usize,
    /// Reset noise s: qpos0 + U(-s, s), velocities U(-s, s).
    #[arg(long, default_value_t = pairlab::sim::models::ModelMeta::default().reset_noise)]
    reset_noise: f64,
}

impl ModelOptions {
    fn meta(&self) -> pairlab::sim::models::ModelMeta {
        pairlab::sim::models::ModelMeta {
            frame_skip: self.frame_skip,
            max_steps: self.max_steps,
            reset_noise: self.reset_noise,
            ..Default::default()
        }
    }
}

pub fn models(cmd: ModelsCmd) -> anyhow::Result<()> {
    use pairlab::sim::models;
    match cmd {
        ModelsCmd::Add {
            project,
            name,
            file,
            options,
        } => {
            let (data, _) = project.resolve(&project.file()?);
            project.open_objects()?;
            let exe =
                std::env::current_exe().context("finding this binary (the model compiler)")?;
            let i = models::add(
                &data,
                &name,
                models::ModelSource::File(&file),
                options.meta(),
                models::Compiler::Child(&exe),
            )?;
            crate::say!(
                "model {}: nq {}, nv {}, {} actuators, observation {} (qpos, qvel), {} steps of {} s",
                i.name,
                i.nq,
                i.nv,
                i.nu,
                i.obs,
                i.max_steps,
                i.dt
            );
        }
        ModelsCmd::CompileChild { dir, file } => {
            let limits = pairlab::sim::mjcf::Limits::from_env()?;
            if let Err(e) = models::compile_child(&dir, file.as_deref(), &limits) {
                let (code, msg) = match e {
                    pairlab::sim::SimError::ModelFile { reason, .. } => {
                        (models::CHILD_COMPILE_ERROR, reason)
                    }
                    e => (models::CHILD_REFUSED, e.to_string()),
                };
                // The message goes to the staging directory (stderr also carries MuJoCo's
                // warnings); the exit status says which kind it is.
                if std::fs::write(dir.join(models::CHILD_ERROR_FILE), &msg).is_err() {
                    eprint!("{msg}");
                }
                std::process::exit(code);
            }
        }
        ModelsCmd::List { project, json } => {
            project.resolve(&project.file()?);
            for i in models::list()? {
                if json {
                    crate::say!("{}", serde_json::to_string(&i)?);
                } else {
                    crate::say!(
                        "{:<28} {:<10} nq {:>3}  nv {:>3}  actions {:>2}  obs {:>3}  {} steps of {} s",
                        i.name,
                        i.source,
                        i.nq,
                        i.nv,
                        i.nu,
                        i.obs,
                        i.max_steps,
                        i.dt
                    );
                }
            }
        }
    }
    Ok(())
}

pub fn project(cmd: ProjectCmd) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        match cmd {
            ProjectCmd::Add {
                project,
                name,
                env,
                question,
                instructions,
                labels_per_pair,
            } => {
                let instructions = match instructions {
                    Some(f) => std::fs::read_to_string(&f)
                        .with_context(|| format!("instructions {}", f.display()))?,
                    None => String::new(),
                };
                // A new data dir is made here (as `pairs add` makes one).
                project.open_objects()?;
                // A native env, or a model known here (Gymnasium's, or the data dir's).
                pairlab::sim::EnvSpec::new(env).dims()?;
                let store = open_store(&project).await?;
                let p = projects::create(
                    &store.write,
                    &projects::NewProject {
                        name,
                        env_id: Some(env.to_string()),
                        question,
                        instructions,
                        labels_per_pair: Some(labels_per_pair),
                    },
                )
                .await?;
                println!(
                    "project {} ({}): {}",
                    p.id,
                    p.name,
                    p.env_id.unwrap_or_default()
                );
            }
            ProjectCmd::Edit {
                project,
                name,
                question,
                instructions,
                labels_per_pair,
            } => {
                let instructions = match instructions {
                    Some(f) => Some(
                        std::fs::read_to_string(&f)
                            .with_context(|| format!("instructions {}", f.display()))?,
                    ),
                    None => None,
                };
                let store = open_store(&project).await?;
                let p = projects::update(
                    &store.write,
                    &name,
                    &projects::ProjectEdit {
                        question,
                        instructions,
                        labels_per_pair,
                    },
                )
                .await?;
                println!(
                    "project {} ({}): {:?}, {} labels per pair",
                    p.id, p.name, p.question, p.labels_per_pair
                );
            }
            ProjectCmd::Example {
                project,
                name,
                kind,
                trajectories,
                index,
                caption,
            } => {
                let objects = project.open_objects()?;
                let store = open_store(&project).await?;
                let p = projects::named(&store.read, &name).await?;
                let env = p.env_id.clone();
                let (video, poster) = tokio::task::spawn_blocking(move || {
                    pairlab::project::ingest::prepare_example(
                        &objects,
                        &trajectories,
                        index,
                        env.as_deref(),
                    )
                })
                .await??;
                let id = projects::add_example(&store.write, p.id, kind, &caption, &video, &poster)
                    .await?;
                println!("example {id} ({kind}) of project {}", p.name);
            }
            ProjectCmd::List { project } => {
                let store = open_store(&project).await?;
                for p in projects::list(&store.read).await? {
                    println!(
                        "{}\t{}\t{}\t{} batches\t{} pairs\t{} labelers\t{} labels\t{} examples",
                        p.project.id,
                        p.project.name,
                        p.project.env_id.as_deref().unwrap_or("any env"),
                        p.batches,
                        p.pairs,
                        p.labelers,
                        p.labels,
                        p.examples
                    );
                }
            }
        }
        anyhow::Ok(())
    })
}

#[derive(Subcommand, Debug)]
pub enum TokenCmd {
    /// Create an API token (admin or reader) and print it (only now).
    Add {
        #[command(flatten)]
        project: Project,
        #[arg(long)]
        name: String,
        /// admin or reader
        #[arg(long, value_parser = parse_role)]
        role: Role,
        /// Hours until the token stops working [default: until revoked]
        #[arg(long)]
        expires_hours: Option<u64>,
    },
    /// Revoke the live tokens with this name: their next request gets 401.
    Revoke {
        #[command(flatten)]
        project: Project,
        #[arg(long)]
        name: String,
    },
}

fn parse_role(s: &str) -> Result<Role, String> {
    Role::parse(s).ok_or_else(|| format!("unknown role {s:?}: use admin or reader"))
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

/// Log lines on stderr, `RUST_LOG` or pairlab's info level.
fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "pairlab=info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
}

pub fn serve(a: ServeArgs) -> anyhow::Result<()> {
    let config = a.server_config()?;
    init_logging();
    runtime()?.block_on(async {
        let app = Application::build(config.clone()).await?;
        let addr = app.local_addr()?;
        // One line a script can read: the address actually bound.
        println!("listening on http://{addr}");
        if let Some(t) = app.new_admin_token() {
            println!("admin token (shown once; keep it): {t}");
        }
        println!(
            "data {} · database {} · objects {}",
            config.data.display(),
            pairlab::store::redact(&config.database),
            config
                .objects
                .as_ref()
                .map_or_else(|| "in the data dir".to_string(), |u| u.to_string())
        );
        use std::io::Write;
        let _ = std::io::stdout().flush();
        app.run_until_stopped(app::shutdown()).await?;
        anyhow::Ok(())
    })
}

#[derive(Args, Debug)]
pub struct WorkerArgs {
    #[command(flatten)]
    pub project: Project,
    /// Jobs run at once.
    #[arg(long, visible_alias = "slots", default_value_t = 1)]
    pub workers: usize,
    /// Claim only these job kinds, separated by commas: names (`render_pairs`) or short names
    /// (`render`, `generate`, `dpo`, `bc`, `ppo`, `sac`, ...). Absent: every kind.
    #[arg(long)]
    pub kinds: Option<String>,
    /// Run jobs on threads of this process, not in supervised child processes.
    #[arg(long)]
    pub jobs_in_process: bool,
    /// Run one job, already claimed by the worker that started this process, and exit (how a
    /// worker runs each job in its own process).
    #[arg(long, hide = true, requires = "attempt")]
    pub job: Option<i64>,
    /// With `--job`: the attempt its worker claimed (every write is fenced by it).
    #[arg(long, hide = true)]
    pub attempt: Option<i64>,
}

/// Runs jobs from the project's database until Ctrl-C / SIGTERM (a job running then is
/// claimed again once its lease expires, as after a crash).
pub fn worker(a: WorkerArgs) -> anyhow::Result<()> {
    let kinds = a
        .kinds
        .as_deref()
        .map(pairlab::jobs::worker::parse_kinds)
        .transpose()
        .map_err(anyhow::Error::msg)?;
    let file = a.project.file()?;
    let (data, database) = a.project.resolve(&file);
    let objects_url = a.project.objects(&file)?;
    init_logging();
    runtime()?.block_on(async {
        let b = Backends::open(
            &data,
            &database,
            objects_url.as_ref(),
            WriterConfig::default(),
        )
        .await?;
        if let Some(id) = a.job {
            return pairlab::jobs::worker::run_one(b.store, b.objects, id, a.attempt.unwrap_or(0))
                .await
                .map_err(anyhow::Error::msg);
        }
        app::run_workers(
            &b,
            a.workers,
            app::runner(a.jobs_in_process, &b, &database)?,
            kinds.clone(),
        );
        match &kinds {
            Some(k) => println!(
                "worker: {} job slots on {}, kinds {}",
                a.workers,
                pairlab::store::redact(&database),
                k.join(", ")
            ),
            None => println!(
                "worker: {} job slots on {}",
                a.workers,
                pairlab::store::redact(&database)
            ),
        }
        app::shutdown().await;
        anyhow::Ok(())
    })
}

pub fn pairs(cmd: PairsCmd) -> anyhow::Result<()> {
    match cmd {
        PairsCmd::Score {
            project,
            strategy,
            policy,
            in_project,
            seed,
        } => score_pairs(project, strategy, policy, in_project, seed),
        PairsCmd::Add(a) => add_pairs(a),
    }
}

fn score_pairs(
    project: Project,
    strategy: pairlab::learn::select::Strategy,
    policy: Option<PathBuf>,
    in_project: String,
    seed: u64,
) -> anyhow::Result<()> {
    let file = project.file()?;
    let (data, database) = project.resolve(&file);
    let objects_url = project.objects(&file)?;
    runtime()?.block_on(async {
        let b = Backends::open(
            &data,
            &database,
            objects_url.as_ref(),
            WriterConfig::default(),
        )
        .await?;
        let p = projects::named(&b.store.read, &in_project).await?;
        let s = pairlab::project::queue::score(
            &b.store,
            &b.objects,
            p.id,
            strategy,
            policy.as_deref(),
            seed,
        )
        .await?;
        println!(
            "scored {} pairs of project {} by {}{}",
            s.pairs,
            p.name,
            s.strategy,
            if s.policy.is_empty() {
                String::new()
            } else {
                format!(" under {}", s.policy)
            }
        );
        anyhow::Ok(())
    })
}

fn add_pairs(a: AddPairsArgs) -> anyhow::Result<()> {
    let AddPairsArgs {
        project,
        trajectories,
        labels_per_pair,
        gold_fraction,
        repeat_fraction,
        no_render,
        camera,
        preset,
        score,
        segment,
        segment_start,
        branch_clip,
        only_terminated,
        max_pairs,
        in_project,
        width,
        height,
        threads,
        seed,
    } = a;
    let file = project.file()?;
    let (data, database) = project.resolve(&file);
    let objects_url = project.objects(&file)?;
    let rt = runtime()?;
    let (Backends { store, objects }, joins) = rt.block_on(async {
        let b = Backends::open(
            &data,
            &database,
            objects_url.as_ref(),
            WriterConfig::default(),
        )
        .await?;
        let p = projects::named(&b.store.read, &in_project).await?;
        anyhow::Ok((b, p))
    })?;
    let cfg = AddPairs {
        trajectories: trajectories.clone(),
        labels_per_pair: labels_per_pair.unwrap_or(joins.labels_per_pair as u32),
        render: !no_render,
        render_choice: RenderChoice {
            camera,
            preset,
            width,
            height,
        },
        threads: threads.unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        }),
        gold_fraction,
        repeat_fraction,
        seed,
        score,
        segment: match branch_clip {
            Some(tail) => Some(
                pairlab::project::ingest::branch_clip_spec(&trajectories, tail)
                    .with_context(|| format!("adding pairs from {}", trajectories.display()))?,
            ),
            None => segment.map(|steps| pairlab::data::segment::SegmentSpec {
                steps,
                start: segment_start,
            }),
        },
        project_id: joins.id,
        project_env: joins.env_id.clone(),
        filter: PairFilter {
            only_terminated,
            max_pairs,
        },
    };
    let t0 = std::time::Instant::now();
    let batch = prepare(&objects, &cfg, &|n| {
        if n % 10 == 0 {
            eprintln!("rendered {n}");
        }
    })
    .with_context(|| format!("adding pairs from {}", trajectories.display()))?;
    let added =
        rt.block_on(async { anyhow::Ok(catalog::add_batch(&store.write, &batch).await?) })?;
    println!(
        "batch {}: {} pairs ({} repeats, {} gold) from {} trajectories{}{} in {:.1} s",
        added.batch,
        added.pairs.len(),
        added.repeats.len(),
        batch.pairs.iter().filter(|p| p.gold).count(),
        added.trajectories.len(),
        if cfg.render {
            ", rendered"
        } else {
            ", not rendered"
        },
        if batch.not_added > 0 {
            format!("; {} of the file's pairs not added", batch.not_added)
        } else {
            String::new()
        },
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

fn hours_ms(what: &str, h: u64, max: u64) -> anyhow::Result<i64> {
    anyhow::ensure!((1..=max).contains(&h), "{what} must be 1 to {max}, got {h}");
    Ok(h as i64 * 3_600_000)
}

/// Tells a running server on the project that access was taken back.
fn touch_epoch(project: &Project) -> anyhow::Result<()> {
    let (data, _) = project.resolve(&project.file()?);
    std::fs::create_dir_all(&data)?;
    auth::touch_epoch(&data)
        .with_context(|| format!("touching {}", auth::epoch_path(&data).display()))
}

async fn open_store(project: &Project) -> anyhow::Result<Store> {
    let (_, database) = project.resolve(&project.file()?);
    Ok(Store::open(&database, WriterConfig::default()).await?)
}

pub fn labeler(cmd: LabelerCmd) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        match cmd {
            LabelerCmd::Add {
                project,
                name,
                invite,
                in_project,
            } => {
                let store = open_store(&project).await?;
                let p = projects::named(&store.read, &in_project).await?;
                let made =
                    auth::create_labeler(&store.write, &name, invite.ttl_ms()?, p.id).await?;
                println!(
                    "labeler {} ({}): {}",
                    made.labeler.id,
                    made.labeler.name,
                    invite.link(&made.invite)
                );
            }
            LabelerCmd::Disable {
                project,
                name,
                labels,
            } => {
                let store = open_store(&project).await?;
                let by = format!(
                    "cli:{}",
                    std::env::var("USER").unwrap_or_else(|_| "unknown".into())
                );
                let found = auth::disable_labeler_with(&store.write, &name, labels, &by).await?;
                touch_epoch(&project)?;
                anyhow::ensure!(found, "no labeler named {name:?}");
                let kept = match labels {
                    pairlab::store::exclusions::DisabledLabels::Keep => {
                        "their labels are kept in training"
                    }
                    pairlab::store::exclusions::DisabledLabels::Exclude => {
                        "their labels are excluded from training"
                    }
                };
                println!(
                    "labeler {name:?} disabled; their sessions ended; {kept} (--labels {labels})"
                );
            }
            LabelerCmd::Invite {
                project,
                name,
                invite,
            } => {
                let store = open_store(&project).await?;
                let made = auth::new_invite(&store.write, &name, invite.ttl_ms()?).await?;
                touch_epoch(&project)?;
                let Some(made) = made else {
                    anyhow::bail!("no labeler named {name:?}");
                };
                println!("{}", invite.link(&made));
            }
        }
        anyhow::Ok(())
    })
}

pub fn token(cmd: TokenCmd) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        match cmd {
            TokenCmd::Add {
                project,
                name,
                role,
                expires_hours,
            } => {
                let ttl = expires_hours
                    .map(|h| hours_ms("--expires-hours", h, 87_600))
                    .transpose()?;
                let store = open_store(&project).await?;
                println!(
                    "{}",
                    auth::create_token(&store.write, &name, role, ttl).await?
                );
            }
            TokenCmd::Revoke { project, name } => {
                let store = open_store(&project).await?;
                let n = auth::revoke_token(&store.write, &name).await?;
                touch_epoch(&project)?;
                anyhow::ensure!(n > 0, "no live token named {name:?}");
                println!("revoked {n} token(s) named {name:?}");
            }
        }
        anyhow::Ok(())
    })
}

#[derive(Args)]
pub struct MigrateArgs {
    #[command(flatten)]
    project: Project,
    /// Copy the database into another one instead: a fresh PostgreSQL database
    /// (`postgres://…`), checked table by table (counts and a content hash) before it commits
    #[arg(long, value_name = "URL")]
    to: Option<String>,
    /// The database to copy with --to [default: the project's, as --database]
    #[arg(long, value_name = "URL", requires = "to")]
    from: Option<String>,
}

pub fn migrate(a: MigrateArgs) -> anyhow::Result<()> {
    let file = a.project.file()?;
    let (data, database) = a.project.resolve(&file);
    if let Some(to) = &a.to {
        let from = a.from.clone().unwrap_or(database);
        let report = runtime()?.block_on(async {
            let source = Store::open(&from, WriterConfig::default())
                .await
                .with_context(|| format!("--from {}", pairlab::store::redact(&from)))?;
            let dest = Store::open(to, WriterConfig::default())
                .await
                .with_context(|| format!("--to {}", pairlab::store::redact(to)))?;
            anyhow::Ok(pairlab::store::copy::copy(&source.write, &dest.write).await?)
        })?;
        for t in &report.tables {
            eprintln!("{:<22} {:>9} rows  sha256 {}", t.table, t.rows, t.sha256);
        }
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    let objects_url = a.project.objects(&file)?;
    let rt = runtime()?;
    let m = rt.block_on(async {
        let Backends { store, objects } = Backends::open(
            &data,
            &database,
            objects_url.as_ref(),
            WriterConfig::default(),
        )
        .await?;
        anyhow::Ok(
            pairlab::project::migrate::trajectories_to_parquet(&store, &objects, |done, all| {
                if done % 256 == 0 || done == all {
                    eprintln!("converted {done} of {all}");
                }
            })
            .await?,
        )
    })?;
    println!("{}", serde_json::to_string(&m)?);
    Ok(())
}

#[derive(Args)]
pub struct ExportArgs {
    #[command(flatten)]
    project: Project,
    /// parquet, pairlab, chosen-rejected, soft (docs/formats.md), or minari: the labeled
    /// trajectories as a Minari dataset under the folder `--out`.
    #[arg(long, default_value = "parquet")]
    format: CliExportFormat,
    /// Which labels: human, synthetic or both.
    #[arg(long, default_value = "human")]
    source: pairlab::project::dataset::Sources,
    /// Only this labeler's labels.
    #[arg(long)]
    labeler: Option<String>,
    /// Only this project's labels (`pairlab project list`).
    #[arg(long = "project", value_name = "NAME")]
    in_project: Option<String>,
    /// Human labels only on pairs whose labels agree at least this much (0 to 1).
    #[arg(long)]
    min_agreement: Option<f64>,
    /// Keep the excluded labels in (`pairlab labels excluded`); by default they are left out
    /// and counted in the printed summary's `excluded`.
    #[arg(long)]
    include_excluded: bool,
    /// The preference file to write.
    #[arg(long)]
    out: PathBuf,
    /// With `--format parquet`: also write the trajectories the labels name, each once, here.
    #[arg(long)]
    trajectories: Option<PathBuf>,
    /// With `--format minari`: the dataset id (`namespace/name-vN`); it goes in
    /// `<out>/<id>/data`, read with `MINARI_DATASETS_PATH=<out>` and `minari.load_dataset(id)`.
    #[arg(long)]
    dataset_id: Option<String>,
}

/// `--format`: one of the label views, or a Minari dataset (a folder, so not served by the API).
#[derive(Clone, Copy, Debug, PartialEq)]
enum CliExportFormat {
    View(pairlab::data::export::ExportFormat),
    Minari,
}

impl std::str::FromStr for CliExportFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "minari" => Ok(CliExportFormat::Minari),
            s => s
                .parse()
                .map(CliExportFormat::View)
                .map_err(|e: String| format!("{e}, or minari (a Minari dataset folder)")),
        }
    }
}

pub fn export(a: ExportArgs) -> anyhow::Result<()> {
    use pairlab::data::export::ExportFormat;
    use pairlab::project::dataset::{self, Selection};
    use pairlab::store::stats::LabelFilter;
    let format = a.format;
    anyhow::ensure!(
        a.trajectories.is_none() || format == CliExportFormat::View(ExportFormat::Parquet),
        "--trajectories goes with --format parquet (the JSON-lines views carry their trajectories)"
    );
    anyhow::ensure!(
        a.dataset_id.is_none() || format == CliExportFormat::Minari,
        "--dataset-id goes with --format minari"
    );
    if let Some(m) = a.min_agreement {
        anyhow::ensure!(
            (0.0..=1.0).contains(&m),
            "--min-agreement must be 0 to 1, got {m}"
        );
    }
    let file = a.project.file()?;
    let (data, database) = a.project.resolve(&file);
    let objects_url = a.project.objects(&file)?;
    let (objects, chosen) = runtime()?.block_on(async {
        let Backends { store, objects } = Backends::open(
            &data,
            &database,
            objects_url.as_ref(),
            WriterConfig::default(),
        )
        .await?;
        let project = match &a.in_project {
            Some(n) => Some(projects::named(&store.read, n).await?.id),
            None => None,
        };
        let sel = Selection {
            sources: a.source,
            filter: LabelFilter {
                labeler: a.labeler.clone(),
                since: None,
                until: None,
                project,
                pair: None,
                upto: None,
            },
            min_agreement: a.min_agreement,
            include_excluded: a.include_excluded,
        };
        anyhow::Ok((objects, dataset::select(&store.read, &sel).await?))
    })?;
    let dataset::Chosen { items, excluded } = chosen;
    // What the exclusions left out goes with every summary printed (`excluded`).
    let with_excluded = |mut v: serde_json::Value| -> anyhow::Result<serde_json::Value> {
        v["excluded"] = serde_json::to_value(&excluded)?;
        Ok(v)
    };
    let format = match format {
        CliExportFormat::View(f) => f,
        CliExportFormat::Minari => {
            let id = a.dataset_id.as_deref().unwrap_or("pairlab/labeled-v0");
            let about = pairlab::data::minari::write::Description {
                author: "pairlab".into(),
                algorithm_name: format!(
                    "pairlab export of the trajectories of {} {} labels",
                    items.len(),
                    a.source
                ),
                description: format!(
                    "Trajectories labeled in the pairlab project at {}; each episode's pairlab_id attribute is the id the Parquet preference export names (chosen, rejected).",
                    data.display()
                ),
            };
            let done = dataset::write_minari(&objects, &items, &a.out, id, about)?;
            println!("{}", with_excluded(serde_json::to_value(&done)?)?);
            return Ok(());
        }
    };
    let summary = if format == ExportFormat::Parquet {
        let done =
            dataset::write_parquet(&objects, &items, Some(&a.out), a.trajectories.as_deref())
                .with_context(|| format!("writing {}", a.out.display()))?;
        with_excluded(serde_json::to_value(done)?)?
    } else {
        let dir = a
            .out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(std::path::Path::new("."));
        let mut tmp = tempfile::NamedTempFile::new_in(dir)?;
        let n = {
            use std::io::Write;
            let mut w = std::io::BufWriter::new(tmp.as_file_mut());
            let n = dataset::write_lines(&objects, format, &items, |l| w.write_all(l.as_bytes()))?;
            w.flush()?;
            n
        };
        tmp.as_file().sync_all()?;
        tmp.persist(&a.out).map_err(|e| e.error)?;
        with_excluded(serde_json::json!({ "preferences": n }))?
    };
    println!("{summary}");
    Ok(())
}
