//! The `pairlab` command. Each subcommand is one `#[derive(Args)]` struct with a `run`: it
//! parses its flags into the library's typed config (the algorithms' configs are flattened in,
//! so their defaults live in one place) and calls into the library.

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

mod episodes;
mod labels;
mod loops;
mod server;
mod train;

// glibc hands large freed blocks back to the OS, and candle's many short-lived tensors then
// page-fault on every reuse; mimalloc keeps them (PPO on CartPole: sys time 15 s -> ~0).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// pairlab: human preferences in, better robot policies out.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run episodes and write them to a trajectory file (Parquet or JSON lines, by its name).
    Rollout(episodes::Rollout),
    /// Convert a trajectory file between Parquet and JSON lines, losslessly.
    Convert(episodes::Convert),
    /// Bring a data dir from before the Parquet store up to date (JSON trajectory objects to
    /// Parquet; safe to stop and run again); with --to, copy the project's SQLite database into
    /// a fresh PostgreSQL one.
    Migrate(server::MigrateArgs),
    /// Export a project's labels: Parquet (preference rows beside a trajectories file) or one of
    /// the JSON-lines views (as `GET /api/v1/export`).
    Export(server::ExportArgs),
    /// Render trajectories into videos (H.264 MP4 at the env's real-time rate) and posters.
    Render(episodes::Render),
    /// Label preference pairs.
    Label {
        #[command(subcommand)]
        how: episodes::Label,
    },
    /// Train a policy.
    Train {
        #[command(subcommand)]
        what: train::Train,
    },
    /// Evaluate a policy checkpoint: return mean, std and 95% CI over episodes.
    Eval(train::Eval),
    /// List the environments with their spaces and limits.
    Envs(episodes::Envs),
    /// Run the labeling server (pages, videos, REST API).
    Serve(pairlab::web::config::ServeArgs),
    /// Register and list MuJoCo models (bring your own robot: render, label and train on it).
    Models {
        #[command(subcommand)]
        how: server::ModelsCmd,
    },
    /// Manage projects (labeling campaigns: env, question, instructions, examples).
    Project {
        #[command(subcommand)]
        how: server::ProjectCmd,
    },
    /// Add pairs to a project.
    Pairs {
        #[command(subcommand)]
        how: server::PairsCmd,
    },
    /// Manage labelers.
    Labeler {
        #[command(subcommand)]
        how: server::LabelerCmd,
    },
    /// Keep labels out of training (a labeler's or single labels) and include them again.
    Labels {
        #[command(subcommand)]
        how: labels::LabelsCmd,
    },
    /// Run a project's loop: rounds of pairs, labels and DPO, each promoted only if better.
    Loop {
        #[command(subcommand)]
        how: loops::LoopCmd,
    },
    /// Run queued jobs from a project's database (beside or instead of the server's workers).
    Worker(server::WorkerArgs),
    /// Manage API tokens.
    Token {
        #[command(subcommand)]
        how: server::TokenCmd,
    },
    /// Import a dataset into a pairlab trajectory file.
    Import {
        #[command(subcommand)]
        from: episodes::Import,
    },
}

/// `println!` that stops quietly when stdout is closed (`pairlab ... | head -1`) instead of
/// panicking on the broken pipe.
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write;
        if writeln!(std::io::stdout(), $($arg)*).is_err() {
            std::process::exit(0);
        }
    }};
}

/// A line of progress: above the bar on a terminal, plain stderr otherwise.
fn log_line(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// A progress bar on stderr (drawn only when stderr is a terminal).
fn progress_bar(len: usize, what: &str) -> indicatif::ProgressBar {
    indicatif::ProgressBar::new(len as u64).with_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{pos}}/{{len}} {what} [{{elapsed_precise}}] {{wide_bar}} eta {{eta}}"
        ))
        .expect("valid template"),
    )
}

fn main() -> ExitCode {
    // candle splits its CPU ops over RAYON_NUM_THREADS threads (default: all cores); on this
    // project's small networks the hand-offs cost more than they save (PPO on CartPole: 3.5k ->
    // 10.9k steps/s with one thread). Rollouts and rendering use pools and threads of their own.
    // A user's own RAYON_NUM_THREADS wins.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: the process is still single-threaded here.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    // MuJoCo's warnings (a deprecated attribute in a model, ...) go to stderr: by default MuJoCo
    // prints them on stdout, where they would break `--json` output, and writes MUJOCO_LOG.TXT
    // into the working directory.
    // SAFETY: the process is still single-threaded here, and the handler only prints.
    unsafe { mujoco_rs::logging::set_log_handler(mujoco_message) };
    // The matches are kept: `train dpo --paper` needs to know which flags were given.
    let matches = Cli::command().get_matches();
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    match run(cli, &matches) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line with the whole cause chain; no backtrace, whatever RUST_BACKTRACE says.
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// MuJoCo's warnings and errors, on stderr (its info and debug messages, such as compile times,
/// are dropped).
fn mujoco_message(m: &mujoco_rs::prelude::MjLogMessage) {
    use mujoco_rs::prelude::MjtLogLevel;
    let level = match m.level() {
        MjtLogLevel::mjLOG_WARNING => "warning",
        MjtLogLevel::mjLOG_ERROR => "error",
        _ => return,
    };
    eprintln!("mujoco {level}: {}", m.subject());
}

fn run(cli: Cli, matches: &clap::ArgMatches) -> anyhow::Result<()> {
    match cli.command {
        Command::Rollout(a) => a.run(),
        Command::Convert(a) => a.run(),
        Command::Migrate(a) => server::migrate(a),
        Command::Export(a) => server::export(a),
        Command::Render(a) => a.run(),
        Command::Label { how } => how.run(),
        Command::Train { what } => {
            let sub = matches
                .subcommand_matches("train")
                .and_then(|m| m.subcommand())
                .map(|(_, m)| m);
            what.run(sub)
        }
        Command::Eval(a) => a.run(),
        Command::Envs(a) => a.run(),
        Command::Serve(a) => server::serve(a),
        Command::Models { how } => server::models(how),
        Command::Project { how } => server::project(how),
        Command::Pairs { how } => server::pairs(how),
        Command::Labeler { how } => server::labeler(how),
        Command::Labels { how } => labels::run(how),
        Command::Loop { how } => loops::run(how),
        Command::Token { how } => server::token(how),
        Command::Worker(a) => server::worker(a),
        Command::Import { from } => from.run(),
    }
}
