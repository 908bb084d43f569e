//! `pairlab loop`: a project's policy improved round after round (`pairlab::loops`). These
//! commands write and read the loop's rows; the server's supervisor (`pairlab serve`) runs it.

use clap::{Args, Subcommand};
use pairlab::learn::select::Strategy;
use pairlab::loops::{self, Control, LoopConfig, LoopView};
use pairlab::store::Store;
use pairlab::store::loops as db;
use pairlab::store::writer::WriterConfig;
use pairlab::web::config::Project;

use crate::say;

#[derive(Subcommand, Debug)]
pub enum LoopCmd {
    /// Start a loop on a project from a policy: each round generates pairs a person can judge
    /// from the current policy, orders the queue by the strategy, waits for the round's labels,
    /// trains DPO from the current policy and promotes it only if its paired evaluation against
    /// it is better. The server (`pairlab serve` on the same data) runs it.
    Start(StartArgs),
    /// The loops, one line each (`--json`: one JSON object a line).
    List {
        #[command(flatten)]
        project: Project,
        #[arg(long)]
        json: bool,
    },
    /// One loop with its rounds (`--json`: as the API shows it).
    Show {
        #[command(flatten)]
        project: Project,
        id: i64,
        #[arg(long)]
        json: bool,
    },
    /// Pause a running loop (the job in flight finishes, nothing new starts).
    Pause {
        #[command(flatten)]
        project: Project,
        id: i64,
    },
    /// Resume a paused loop.
    Resume {
        #[command(flatten)]
        project: Project,
        id: i64,
    },
    /// Stop a loop for good (the job in flight is cancelled).
    Stop {
        #[command(flatten)]
        project: Project,
        id: i64,
    },
}

#[derive(Args, Debug)]
pub struct StartArgs {
    #[command(flatten)]
    project: Project,
    /// The project whose labels train it and whose queue it fills.
    #[arg(long = "project", value_name = "NAME", default_value = "default")]
    name: String,
    /// The policy checkpoint it starts from.
    #[arg(long)]
    policy: String,
    /// New usable human labels that start a round's training.
    #[arg(long, default_value_t = 100)]
    labels_per_round: usize,
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// The queue's order: uncertainty, gap or random.
    #[arg(long, default_value = "uncertainty")]
    strategy: Strategy,
    /// Pairs per round (and per top-up) [default: enough for a round's labels and a fifth more].
    #[arg(long)]
    pairs_per_round: Option<usize>,
    /// Held-out episodes of the paired evaluation against the parent.
    #[arg(long, default_value_t = 100)]
    eval_episodes: usize,
    /// Promote only when the paired interval's lower end is above this (return units).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    min_gain: f64,
    /// DPO's settings as JSON (`train_dpo`'s fields, e.g. '{"epochs": 5, "beta": 0.5}').
    #[arg(long, default_value = "{}")]
    dpo: String,
}

async fn open_store(project: &Project) -> anyhow::Result<Store> {
    let (_, database) = project.resolve(&project.file()?);
    Ok(Store::open(&database, WriterConfig::default()).await?)
}

/// A loop in a few lines: its state, current policy and each round.
fn describe(v: &LoopView) -> String {
    let l = &v.row;
    let mut s = format!(
        "loop {} on project {}: {}{}\n  base {}\n  current {}",
        l.id,
        l.project,
        l.state.as_str(),
        l.reason
            .as_deref()
            .map(|r| format!(" ({r})"))
            .unwrap_or_default(),
        l.base,
        l.current
    );
    for r in &v.rounds {
        let r0 = &r.round;
        s.push_str(&format!("\n  round {}: {}", r0.round, r0.stage.as_str()));
        if let Some(n) = r.new_labels {
            s.push_str(&format!(
                ", {n}/{} new labels",
                v.config["labels_per_round"]
            ));
        }
        if let Some(u) = r0.labels_used {
            s.push_str(&format!(", trained on {u} labels"));
        }
        if let Some(why) = &r0.reason {
            s.push_str(&format!("; {why}"));
        }
    }
    s
}

pub fn run(cmd: LoopCmd) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        match cmd {
            LoopCmd::Start(a) => {
                let store = open_store(&a.project).await?;
                let dpo: serde_json::Value = serde_json::from_str(&a.dpo)
                    .map_err(|e| anyhow::anyhow!("--dpo is not JSON: {e}"))?;
                let c = LoopConfig {
                    project: a.name,
                    policy: a.policy,
                    labels_per_round: a.labels_per_round,
                    rounds: a.rounds,
                    strategy: a.strategy,
                    pairs_per_round: a.pairs_per_round,
                    eval_episodes: a.eval_episodes,
                    min_gain: a.min_gain,
                    ..Default::default()
                };
                let mut body = serde_json::to_value(&c)?;
                body["dpo"] = dpo;
                let l = loops::start(&store, body).await?;
                say!(
                    "loop {} started on project {}: {} rounds of {} labels, the queue by {}; `pairlab serve` on this data runs it",
                    l.id,
                    l.project,
                    c.rounds,
                    c.labels_per_round,
                    c.strategy
                );
            }
            LoopCmd::List { project, json } => {
                let store = open_store(&project).await?;
                for l in db::list(&store.read, None).await? {
                    let v = loops::view(&store, l).await?;
                    if json {
                        say!("{}", serde_json::to_string(&v)?);
                    } else {
                        let last = v.rounds.last();
                        say!(
                            "{}\t{}\t{}\tround {} {}\t{}",
                            v.row.id,
                            v.row.project,
                            v.row.state.as_str(),
                            last.map_or(0, |r| r.round.round),
                            last.map_or("", |r| r.round.stage.as_str()),
                            v.row.current
                        );
                    }
                }
            }
            LoopCmd::Show { project, id, json } => {
                let store = open_store(&project).await?;
                let l = db::get(&store.read, id)
                    .await?
                    .ok_or_else(|| anyhow::anyhow!("no loop {id}"))?;
                let v = loops::view(&store, l).await?;
                if json {
                    say!("{}", serde_json::to_string(&v)?);
                } else {
                    say!("{}", describe(&v));
                }
            }
            LoopCmd::Pause { project, id } => control(&project, id, Control::Pause).await?,
            LoopCmd::Resume { project, id } => control(&project, id, Control::Resume).await?,
            LoopCmd::Stop { project, id } => control(&project, id, Control::Stop).await?,
        }
        anyhow::Ok(())
    })
}

async fn control(project: &Project, id: i64, c: Control) -> anyhow::Result<()> {
    let (data, database) = project.resolve(&project.file()?);
    let store = Store::open(&database, WriterConfig::default()).await?;
    let l = loops::control(&store, &data, id, c).await?;
    say!("loop {} is {}", l.id, l.state.as_str());
    Ok(())
}
