//! The checks a job passes before it is queued and again before it runs: every count in its
//! range ([`limits`]), the memory and disk it plans against what the machine has free,
//! settings that could only fail later, files that must exist — and be regular files: a job
//! that opens a FIFO or a device blocks in its read forever (and the server, when the check
//! itself reads it), so every file a job reads is looked at (never opened) first.

use std::path::Path;

use super::limits;
use super::spec::{ActiveMode, JobSpec};
use crate::data::prefs::Score;
use crate::rollout::PolicyChoice;
use crate::sim::EnvSpec;

impl JobSpec {
    /// Checks what can be checked before queueing and again before running: every count in
    /// its range ([`limits`]), the memory and disk a job plans against what `m` has free,
    /// settings that could only fail later, files that must exist.
    pub fn check(&self, m: &limits::Machine) -> Result<(), String> {
        // First: the other checks read some of these files (a checkpoint's config).
        self.inputs()?;
        self.bounds(m)?;
        self.settings()
    }

    /// Every input path that exists is what the job will read: a regular file where a file is
    /// read, a directory whose files are regular where a directory is (a checkpoint, a Minari
    /// dataset). Paths that do not exist are left to [`JobSpec::settings`], which names them.
    fn inputs(&self) -> Result<(), String> {
        match self {
            JobSpec::GeneratePairs(g) => match &g.policy {
                PolicyChoice::Checkpoint(p) => checkpoint_dir("policy checkpoint", p),
                _ => Ok(()),
            },
            JobSpec::TrainDpo(d) => checkpoint_dir("base checkpoint", Path::new(&d.base)),
            JobSpec::DpoSearch(s) => checkpoint_dir("base checkpoint", Path::new(&s.base)),
            JobSpec::ActiveLearning(a) => checkpoint_dir("base checkpoint", Path::new(&a.base)),
            JobSpec::TrainBc(b) => regular_file("demonstrations", Path::new(&b.data)),
            JobSpec::Evaluate(e) => {
                checkpoint_dir("checkpoint", Path::new(&e.checkpoint))?;
                match &e.base {
                    Some(b) => checkpoint_dir("base checkpoint", Path::new(b)),
                    None => Ok(()),
                }
            }
            JobSpec::ImportMinari(m) => {
                let dir = Path::new(&m.dataset);
                within_dir(
                    "dataset",
                    dir,
                    &["data/metadata.json", "data/main_data.hdf5"],
                )
            }
            JobSpec::TrainPpo(_) | JobSpec::TrainSac(_) | JobSpec::RenderPairs(_) => Ok(()),
        }
    }

    /// Ranges and resource estimates ([`limits`]).
    fn bounds(&self, m: &limits::Machine) -> Result<(), String> {
        use limits::{
            Estimate, MAX_BATCH, MAX_EPISODES, MAX_EPOCHS, MAX_PAIRS, MAX_ROUNDS, MAX_STEPS, range,
        };
        let base_env = |p: &str| {
            crate::policy::read_config(Path::new(p))
                .ok()
                .map(|c| c.env_id)
        };
        match self {
            JobSpec::GeneratePairs(g) => {
                range("pairs", g.pairs, 1, MAX_PAIRS)?;
                if let Some(k) = g.labels_per_pair {
                    range("labels_per_pair", k as usize, 0, 100)?;
                }
                Estimate::pairs(g.env, g.pairs, g.render)
                    .fits(&format!("generate_pairs of {} {} pairs", g.pairs, g.env), m)?;
            }
            JobSpec::TrainDpo(d) => {
                range("epochs", d.dpo.epochs, 1, MAX_EPOCHS)?;
                range("batch", d.dpo.batch, 1, MAX_BATCH)?;
                range("eval_episodes", d.dpo.eval_episodes, 0, MAX_EPISODES)?;
                range(
                    "final_eval_episodes",
                    d.final_eval.episodes,
                    0,
                    MAX_EPISODES,
                )?;
            }
            JobSpec::TrainBc(b) => {
                range("epochs", b.bc.epochs, 1, MAX_EPOCHS)?;
                range("batch", b.bc.batch, 1, MAX_BATCH)?;
                limits::bc_network(&b.bc, m)?;
            }
            JobSpec::TrainPpo(p) => {
                range("steps", p.ppo.steps, 1, MAX_STEPS)?;
                range("n_envs", p.ppo.n_envs, 1, 4_096)?;
                range("eval_episodes", p.eval_episodes, 0, MAX_EPISODES)?;
                if let Ok(e) = EnvSpec::new(p.env).build() {
                    Estimate::ppo(p.ppo.n_envs, e.obs_dim(), e.action_space().dim())
                        .fits(&format!("train_ppo with {} envs", p.ppo.n_envs), m)?;
                    let (obs, act) = (e.obs_dim(), e.action_space().dim());
                    limits::ppo_networks(&p.ppo.hidden, obs, act, p.ppo.batch, m)?;
                } else {
                    limits::ppo_networks(&p.ppo.hidden, 1, 1, p.ppo.batch, m)?;
                }
            }
            JobSpec::TrainSac(t) => {
                range("total_steps", t.sac.total_steps, 1, MAX_STEPS)?;
                range("buffer_size", t.sac.buffer_size, 1, MAX_STEPS)?;
                range("batch", t.sac.batch, 1, MAX_BATCH)?;
                range("utd", t.sac.utd, 1, 64)?;
                range("log_every", t.sac.log_every, 1, MAX_STEPS)?;
                range("eval_episodes", t.eval_episodes, 0, MAX_EPISODES)?;
                if let Ok(e) = EnvSpec::new(t.env).build() {
                    Estimate::sac(
                        t.sac.buffer_size.min(t.sac.total_steps),
                        e.obs_dim(),
                        e.action_space().dim(),
                    )
                    .fits(
                        &format!("train_sac with a {}-transition buffer", t.sac.buffer_size),
                        m,
                    )?;
                    let (obs, act) = (e.obs_dim(), e.action_space().dim());
                    limits::sac_networks(&t.sac.hidden, obs, act, t.sac.batch, m)?;
                } else {
                    limits::sac_networks(&t.sac.hidden, 1, 1, t.sac.batch, m)?;
                }
            }
            JobSpec::Evaluate(e) => range("episodes", e.episodes, 2, MAX_EPISODES)?,
            JobSpec::ImportMinari(_) => {}
            JobSpec::RenderPairs(r) => range("pairs", r.pairs, 1, 10_000)?,
            JobSpec::DpoSearch(s) => {
                range("trials", s.space.trials, 1, 200)?;
                range("epochs", s.epochs, 1, MAX_EPOCHS)?;
                range("batch", s.batch, 1, MAX_BATCH)?;
                range("eval_episodes", s.eval_episodes, 0, MAX_EPISODES)?;
                range(
                    "final_eval_episodes",
                    s.final_eval.episodes,
                    0,
                    MAX_EPISODES,
                )?;
            }
            JobSpec::ActiveLearning(a) => {
                for &size in &a.sizes {
                    range("sizes", size, 1, MAX_PAIRS)?;
                }
                range("seed_pairs", a.seed_pairs, 0, MAX_PAIRS)?;
                range("rounds", a.rounds, 1, MAX_ROUNDS)?;
                range("batch", a.batch, 1, MAX_PAIRS)?;
                range("pool", a.pool, 1, MAX_PAIRS)?;
                range("epochs", a.epochs, 1, MAX_EPOCHS)?;
                range("dpo_batch", a.dpo_batch, 1, MAX_BATCH)?;
                range("eval_episodes", a.eval_episodes, 0, MAX_EPISODES)?;
                range(
                    "final_eval_episodes",
                    a.final_eval_episodes,
                    2,
                    MAX_EPISODES,
                )?;
                if a.on_policy
                    && let Some(env) = base_env(&a.base)
                {
                    Estimate::pairs(env, a.pool, false)
                        .fits(&format!("an on-policy pool of {} pairs", a.pool), m)?;
                }
            }
        }
        Ok(())
    }

    /// Settings that could only fail later, and files that must exist.
    fn settings(&self) -> Result<(), String> {
        let exists = |what: &str, p: &str| {
            if p.is_empty() {
                Err(format!("{what} is required"))
            } else if Path::new(p).exists() {
                Ok(())
            } else {
                Err(format!("{what} {p:?} does not exist on the server"))
            }
        };
        // DPO (and the active-learning and search jobs built on it) fine-tunes a Gaussian
        // policy: a categorical one has no continuous log-likelihood to move.
        let gaussian = |what: &str, p: &str| match crate::policy::read_config(Path::new(p)) {
            Ok(c) if c.is_categorical() => Err(format!(
                "{what} {p:?} is a categorical policy for {} (discrete actions); DPO fine-tunes Gaussian policies (Box actions) only",
                c.env_id
            )),
            _ => Ok(()),
        };
        let grad_norm = |m: Option<f64>| match m {
            Some(m) if !(m > 0.0 && m.is_finite()) => {
                Err(format!("max_grad_norm must be > 0, got {m}"))
            }
            _ => Ok(()),
        };
        match self {
            JobSpec::GeneratePairs(g) => {
                let sampling = matches!(g.policy, PolicyChoice::Checkpoint(_));
                if let Some(w) = g.branch {
                    let max = EnvSpec::new(g.env)
                        .build()
                        .map_err(|e| e.to_string())?
                        .max_episode_steps();
                    if w == 0 || w > max || !sampling {
                        return Err(format!(
                            "branch {w}: a branch window needs a checkpoint policy and 1 to {max} steps ({})",
                            g.env
                        ));
                    }
                }
                if g.branch_before_end.is_some() && g.branch.is_none() {
                    return Err("branch_before_end places a branch pair's window: it needs branch (the window's steps)".into());
                }
                if !(g.temperature > 0.0 && g.temperature.is_finite()) {
                    return Err(format!("temperature must be > 0, got {}", g.temperature));
                }
                if g.segment.is_none() && g.segment_start.is_some() {
                    return Err("segment_start needs segment (the clip's steps)".into());
                }
                if let Some(s) = g.segment {
                    let max = EnvSpec::new(g.env)
                        .build()
                        .map_err(|e| e.to_string())?
                        .max_episode_steps();
                    if s == 0 || s > max {
                        return Err(format!(
                            "segment {s}: a segment is 1 to {max} steps ({})",
                            g.env
                        ));
                    }
                    if g.score == Score::Task {
                        return Err("segment: a segment pair's synthetic label compares the shown steps' rewards; score task needs whole episodes".into());
                    }
                }
                if let PolicyChoice::Checkpoint(p) = &g.policy {
                    exists("policy checkpoint", &p.display().to_string())?;
                }
                Ok(())
            }
            JobSpec::TrainDpo(d) => {
                exists("base checkpoint", &d.base)?;
                gaussian("base checkpoint", &d.base)?;
                let c = &d.dpo;
                if !(c.beta > 0.0 && c.beta.is_finite() && c.lr > 0.0 && c.lr.is_finite()) {
                    return Err(format!(
                        "beta and lr must be > 0 (beta {}, lr {})",
                        c.beta, c.lr
                    ));
                }
                if !(c.lambda >= 0.0 && c.lambda.is_finite()) {
                    return Err(format!("lambda must be >= 0, got {}", c.lambda));
                }
                if !(0.0..1.0).contains(&c.val_frac) {
                    return Err(format!("val_frac must be in [0, 1), got {}", c.val_frac));
                }
                grad_norm(c.max_grad_norm)?;
                if let Some(a) = d.min_agreement
                    && !(0.0..=1.0).contains(&a)
                {
                    return Err(format!("min_agreement must be in [0, 1], got {a}"));
                }
                Ok(())
            }
            JobSpec::TrainBc(b) => exists("demonstrations", &b.data),
            JobSpec::TrainPpo(_) => Ok(()),
            JobSpec::TrainSac(t) => {
                let ok = !t.run.is_empty()
                    && t.run.len() <= 64
                    && t.run
                        .chars()
                        .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
                if !ok {
                    return Err(format!(
                        "run must be 1 to 64 letters, digits, '-' or '_', got {:?}",
                        t.run
                    ));
                }
                if let Ok(e) = EnvSpec::new(t.env).build()
                    && !matches!(e.action_space(), crate::sim::ActionSpace::Box { .. })
                {
                    return Err(format!(
                        "SAC needs Box actions; {} has discrete ones",
                        t.env
                    ));
                }
                Ok(())
            }
            JobSpec::Evaluate(e) => exists("checkpoint", &e.checkpoint),
            JobSpec::ImportMinari(m) => exists("dataset", &m.dataset),
            JobSpec::ActiveLearning(a) => {
                exists("base checkpoint", &a.base)?;
                gaussian("base checkpoint", &a.base)?;
                grad_norm(a.max_grad_norm)?;
                if a.strategies.is_empty() {
                    return Err(
                        "strategies must name at least one of random, gap, uncertainty".into(),
                    );
                }
                match a.mode {
                    ActiveMode::Sweep => {
                        if a.sizes.is_empty() || a.sizes.contains(&0) {
                            return Err(
                                "sizes must be a non-empty list of positive dataset sizes".into()
                            );
                        }
                    }
                    ActiveMode::Iterative => {
                        if a.rounds == 0 || a.batch == 0 || a.seed_pairs < 2 {
                            return Err(format!(
                                "iterative active learning needs rounds >= 1, batch >= 1 and seed_pairs >= 2 (rounds {}, batch {}, seed_pairs {})",
                                a.rounds, a.batch, a.seed_pairs
                            ));
                        }
                        if a.on_policy && a.pool < a.batch.max(a.seed_pairs) {
                            return Err(format!(
                                "pool ({}) must hold at least batch ({}) and seed_pairs ({}) candidates",
                                a.pool, a.batch, a.seed_pairs
                            ));
                        }
                        if let Some(t) = a.temperature
                            && !(t > 0.0 && t.is_finite())
                        {
                            return Err(format!("temperature must be > 0, got {t}"));
                        }
                        if a.branch == Some(0) {
                            return Err("branch must be at least 1 step (or null)".into());
                        }
                    }
                }
                Ok(())
            }
            JobSpec::DpoSearch(s) => {
                exists("base checkpoint", &s.base)?;
                gaussian("base checkpoint", &s.base)?;
                grad_norm(s.max_grad_norm)?;
                s.space.check()
            }
            JobSpec::RenderPairs(_) => Ok(()),
        }
    }
}

/// What `m` is, in words, when it is not a regular file or a directory.
fn kind_of(m: &std::fs::Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let t = m.file_type();
    if t.is_fifo() {
        "a FIFO (named pipe)"
    } else if t.is_socket() {
        "a socket"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_dir() {
        "a directory"
    } else if t.is_file() {
        "a regular file"
    } else {
        "not a regular file"
    }
}

/// `p`, if it exists, is a regular file (links followed): anything else — a FIFO, a device, a
/// socket, a directory — is refused by name, without opening it (opening a FIFO blocks).
fn regular_file(what: &str, p: &Path) -> Result<(), String> {
    match std::fs::metadata(p) {
        Ok(m) if !m.is_file() => Err(format!(
            "{what} {p:?} is {}, not a regular file: a job reads only regular files",
            kind_of(&m)
        )),
        _ => Ok(()),
    }
}

/// `dir`, if it exists, is a directory, and each of `files` in it that exists is a regular file.
fn within_dir(what: &str, dir: &Path, files: &[&str]) -> Result<(), String> {
    match std::fs::metadata(dir) {
        Ok(m) if !m.is_dir() => {
            return Err(format!(
                "{what} {dir:?} is {}, not a directory",
                kind_of(&m)
            ));
        }
        Ok(_) => {}
        Err(_) => return Ok(()),
    }
    for f in files {
        regular_file(&format!("{what}'s {f}"), &dir.join(f))?;
    }
    Ok(())
}

/// A policy checkpoint: a directory whose `config.json` and `model.safetensors` are regular
/// files (where they exist; a missing one is the loader's to name).
fn checkpoint_dir(what: &str, dir: &Path) -> Result<(), String> {
    within_dir(what, dir, &["config.json", "model.safetensors"])
}

#[cfg(test)]
mod input_tests {
    use super::*;

    /// A FIFO at `p` (mkfifo(1)).
    fn fifo(p: &Path) {
        let ok = std::process::Command::new("mkfifo")
            .arg(p)
            .status()
            .expect("mkfifo")
            .success();
        assert!(ok, "mkfifo {p:?}");
    }

    #[test]
    fn inputs_that_are_not_regular_files_are_refused_by_name_without_blocking() {
        let dir = tempfile::tempdir().unwrap();
        let pipe = dir.path().join("demos.jsonl");
        fifo(&pipe);
        let e = regular_file("demonstrations", &pipe).unwrap_err();
        assert!(
            e.contains("demos.jsonl") && e.contains("FIFO") && e.contains("not a regular file"),
            "{e}"
        );
        let e = regular_file("demonstrations", dir.path()).unwrap_err();
        assert!(e.contains("a directory, not a regular file"), "{e}");
        let e = regular_file("demonstrations", Path::new("/dev/zero")).unwrap_err();
        assert!(e.contains("character device"), "{e}");
        assert!(regular_file("demonstrations", &dir.path().join("absent")).is_ok());

        // A checkpoint whose config is a FIFO: refused before anything reads it.
        let ck = dir.path().join("ck");
        std::fs::create_dir(&ck).unwrap();
        std::fs::write(ck.join("model.safetensors"), b"x").unwrap();
        assert!(checkpoint_dir("base checkpoint", &ck).is_ok());
        fifo(&ck.join("config.json"));
        let e = checkpoint_dir("base checkpoint", &ck).unwrap_err();
        assert!(
            e.contains("base checkpoint's config.json") && e.contains("FIFO"),
            "{e}"
        );
        let e = checkpoint_dir("checkpoint", &pipe).unwrap_err();
        assert!(e.contains("not a directory"), "{e}");
    }
}
