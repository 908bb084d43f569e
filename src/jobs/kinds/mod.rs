//! The job kinds, one file each: its parameters, its check and its runner, top to bottom. The
//! list at the bottom is the only place the kinds are named together: [`JobSpec`] and its
//! dispatch are built from it. A new kind is its file, its `mod` line and its line in the list:
//! the `mod` lines stay outside the macro because rustfmt (and so `cargo fmt --check`) does not
//! see files declared inside one.

use serde::{Deserialize, Serialize};

use super::limits::Machine;
use super::{Ctx, Job, JobEnd, JobError};

pub mod active_learning;
pub mod dpo_search;
pub mod evaluate;
pub mod generate_pairs;
pub mod import_minari;
pub mod render_pairs;
pub mod score_queue;
pub mod train_bc;
pub mod train_dpo;
pub mod train_ppo;
pub mod train_sac;

/// Each kind once, as `file::Params`: its file under `kinds/`, and its parameter type, which
/// names its [`JobSpec`] variant (serde's snake_case of it is the kind's name).
macro_rules! kinds {
    ($($file:ident :: $kind:ident),* $(,)?) => {
        $(pub use $file::$kind;)*

        /// Every kind's name ([`Job::KIND`]), in the list's order.
        pub const KINDS: &[&str] = &[$(<$kind as Job>::KIND,)*];

        /// A job and its parameters, as the API takes them: `{"kind": ..., "params": {...}}`.
        #[derive(Clone, Debug, Serialize, Deserialize)]
        #[serde(tag = "kind", content = "params", rename_all = "snake_case")]
        pub enum JobSpec {
            $($kind($kind),)*
        }

        impl JobSpec {
            /// The kind's name ([`Job::KIND`]).
            pub fn kind(&self) -> &'static str {
                match self {
                    $(JobSpec::$kind(_) => <$kind as Job>::KIND,)*
                }
            }

            /// Every kind with its defaults.
            pub fn every_default() -> Vec<JobSpec> {
                vec![$(JobSpec::$kind(<$kind>::default()),)*]
            }

            /// Just the parameters, as they are stored.
            pub(super) fn params(&self) -> Result<serde_json::Value, serde_json::Error> {
                match self {
                    $(JobSpec::$kind(j) => serde_json::to_value(j),)*
                }
            }

            pub(super) fn admit(&self) -> Result<(), JobError> {
                match self {
                    $(JobSpec::$kind(j) => j.admit(),)*
                }
            }

            /// Checks what can be checked before queueing and again before running
            /// ([`Job::check`]).
            pub fn check(&self, m: &Machine) -> Result<(), JobError> {
                match self {
                    $(JobSpec::$kind(j) => j.check(m),)*
                }
            }

            /// Runs the job ([`Job::run`]).
            pub fn run(&self, ctx: &Ctx) -> Result<(), JobEnd> {
                match self {
                    $(JobSpec::$kind(j) => j.run(ctx),)*
                }
            }
        }
    };
}

kinds! {
    generate_pairs::GeneratePairs,
    train_dpo::TrainDpo,
    train_bc::TrainBc,
    train_ppo::TrainPpo,
    train_sac::TrainSac,
    evaluate::Evaluate,
    import_minari::ImportMinari,
    render_pairs::RenderPairs,
    dpo_search::DpoSearch,
    active_learning::ActiveLearning,
    score_queue::ScoreQueue,
}
