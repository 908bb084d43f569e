//! `pairlab labels`: keeping labels out of training (exclusions, `store::exclusions`); every
//! export and DPO job leaves the excluded labels out and records what it left out.

use clap::{Args, Subcommand};
use pairlab::store::Store;
use pairlab::store::exclusions::{self, Target};
use pairlab::store::writer::WriterConfig;
use pairlab::web::config::Project;

use crate::say;

#[derive(Subcommand, Debug)]
pub enum LabelsCmd {
    /// Exclude a labeler's labels (also those they make later) or one label from every export
    /// and DPO job; prints the exclusion as JSON.
    Exclude(Change),
    /// Include excluded labels again (the exclusion stays in the history); prints it as JSON.
    Include(Change),
    /// List the live exclusions (with `--history`, also the ended ones), one JSON object a line.
    Excluded {
        #[command(flatten)]
        project: Project,
        /// Also the exclusions ended by `labels include`.
        #[arg(long)]
        history: bool,
        /// Only this project's labelers and labels.
        #[arg(long = "project", value_name = "NAME")]
        in_project: Option<String>,
    },
}

/// A labeler or one label, and why.
#[derive(Args, Debug)]
#[group(id = "target", required = true, multiple = false, args = ["labeler", "label"])]
pub struct Change {
    #[command(flatten)]
    project: Project,
    /// A labeler's name.
    #[arg(long)]
    labeler: Option<String>,
    /// A label's id (`GET /api/v1/labels`).
    #[arg(long)]
    label: Option<i64>,
    /// Why (kept with the exclusion).
    #[arg(long, default_value = "")]
    reason: String,
    /// Refuse unless the labeler or label is of this project.
    #[arg(long = "project", value_name = "NAME")]
    in_project: Option<String>,
}

impl Change {
    fn target(&self) -> Target {
        match (&self.labeler, self.label) {
            (Some(n), _) => Target::Labeler(n.clone()),
            (None, Some(id)) => Target::Label(id),
            (None, None) => unreachable!("clap requires one of --labeler and --label"),
        }
    }
}

async fn open_store(project: &Project) -> anyhow::Result<Store> {
    let (_, database) = project.resolve(&project.file()?);
    Ok(Store::open(&database, WriterConfig::default()).await?)
}

/// Who changed it: `cli:<user>`.
fn who() -> String {
    let user = std::env::var("USER").unwrap_or_else(|_| "unknown".into());
    format!("cli:{user}")
}

pub fn run(cmd: LabelsCmd) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        match cmd {
            LabelsCmd::Exclude(c) => {
                let store = open_store(&c.project).await?;
                if let Some(p) = &c.in_project {
                    pairlab::store::projects::named(&store.read, p).await?;
                }
                let e = exclusions::exclude(
                    &store.write,
                    &c.target(),
                    c.in_project.as_deref(),
                    &c.reason,
                    &who(),
                )
                .await?;
                say!("{}", serde_json::to_string(&e)?);
            }
            LabelsCmd::Include(c) => {
                let store = open_store(&c.project).await?;
                if let Some(p) = &c.in_project {
                    pairlab::store::projects::named(&store.read, p).await?;
                }
                let e = exclusions::include(
                    &store.write,
                    &c.target(),
                    c.in_project.as_deref(),
                    &c.reason,
                    &who(),
                )
                .await?;
                say!("{}", serde_json::to_string(&e)?);
            }
            LabelsCmd::Excluded {
                project,
                history,
                in_project,
            } => {
                let store = open_store(&project).await?;
                let p = match &in_project {
                    Some(n) => Some(pairlab::store::projects::named(&store.read, n).await?.id),
                    None => None,
                };
                for e in exclusions::list(&store.read, history, p).await? {
                    say!("{}", serde_json::to_string(&e)?);
                }
            }
        }
        anyhow::Ok(())
    })
}
