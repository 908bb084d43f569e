//! The checks the job kinds share, before a job is queued and again before it runs: files
//! that must exist, and be regular files (a job that opens a FIFO or a device blocks in its
//! read forever, and the server with it when the check itself reads it, so every file a job
//! reads is looked at, never opened, first), and a base policy DPO can fine-tune. Each kind's
//! own check is in its file under `kinds/`, in the order inputs (the other checks read some of
//! them: a checkpoint's config), ranges and estimates ([`super::limits`]), settings.

use std::path::Path;

use super::JobError;

/// `p` names a file or directory that exists: `what is required` where it is empty.
pub(super) fn exists(what: &str, p: &str) -> Result<(), JobError> {
    if p.is_empty() {
        Err(JobError::refused(format!("{what} is required")))
    } else if Path::new(p).exists() {
        Ok(())
    } else {
        Err(JobError::refused(format!(
            "{what} {p:?} does not exist on the server"
        )))
    }
}

/// DPO (and the active-learning and search jobs built on it) fine-tunes a Gaussian policy: a
/// categorical one has no continuous log-likelihood to move.
pub(super) fn gaussian(what: &str, p: &str) -> Result<(), JobError> {
    match crate::policy::read_config(Path::new(p)) {
        Ok(c) if c.is_categorical() => Err(JobError::refused(format!(
            "{what} {p:?} is a categorical policy for {} (discrete actions); DPO fine-tunes Gaussian policies (Box actions) only",
            c.env_id
        ))),
        _ => Ok(()),
    }
}

/// The env of the checkpoint at `p`, where its config reads.
pub(super) fn checkpoint_env(p: &str) -> Option<crate::sim::EnvId> {
    crate::policy::read_config(Path::new(p))
        .ok()
        .map(|c| c.env_id)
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
pub(super) fn regular_file(what: &str, p: &Path) -> Result<(), JobError> {
    match std::fs::metadata(p) {
        Ok(m) if !m.is_file() => Err(JobError::refused(format!(
            "{what} {p:?} is {}, not a regular file: a job reads only regular files",
            kind_of(&m)
        ))),
        _ => Ok(()),
    }
}

/// `dir`, if it exists, is a directory, and each of `files` in it that exists is a regular file.
pub(super) fn within_dir(what: &str, dir: &Path, files: &[&str]) -> Result<(), JobError> {
    match std::fs::metadata(dir) {
        Ok(m) if !m.is_dir() => {
            return Err(JobError::refused(format!(
                "{what} {dir:?} is {}, not a directory",
                kind_of(&m)
            )));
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
pub(super) fn checkpoint_dir(what: &str, dir: &Path) -> Result<(), JobError> {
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
        let e = regular_file("demonstrations", &pipe)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("demos.jsonl") && e.contains("FIFO") && e.contains("not a regular file"),
            "{e}"
        );
        let e = regular_file("demonstrations", dir.path())
            .unwrap_err()
            .to_string();
        assert!(e.contains("a directory, not a regular file"), "{e}");
        let e = regular_file("demonstrations", Path::new("/dev/zero"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("character device"), "{e}");
        assert!(regular_file("demonstrations", &dir.path().join("absent")).is_ok());

        // A checkpoint whose config is a FIFO: refused before anything reads it.
        let ck = dir.path().join("ck");
        std::fs::create_dir(&ck).unwrap();
        std::fs::write(ck.join("model.safetensors"), b"x").unwrap();
        assert!(checkpoint_dir("base checkpoint", &ck).is_ok());
        fifo(&ck.join("config.json"));
        let e = checkpoint_dir("base checkpoint", &ck)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("base checkpoint's config.json") && e.contains("FIFO"),
            "{e}"
        );
        let e = checkpoint_dir("checkpoint", &pipe).unwrap_err().to_string();
        assert!(e.contains("not a directory"), "{e}");
    }
}
