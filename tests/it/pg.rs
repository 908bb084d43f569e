//! A real PostgreSQL 15 server for the database tests: Debian's `postgresql-15` (scripts/setup.sh),
//! a throwaway cluster made with `initdb` under a temp dir and run as the `postgres` user when
//! the tests run as root (initdb refuses root), bound to 127.0.0.1 on a port chosen here, once
//! per test run, ended with the test process. `PAIRLAB_TEST_DATABASE=postgres://…` points the
//! tests at another server instead (each test makes a database of its own on it). Under
//! `CI=true` a server that cannot start fails the test; elsewhere the test says it skipped.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

pub struct Pg {
    /// `postgres://user@127.0.0.1:port` (no database).
    pub server: String,
}

impl Pg {
    /// A new, empty database on the server; its URL.
    pub async fn database(&self, name: &str) -> String {
        use sqlx::Connection;
        static N: AtomicUsize = AtomicUsize::new(0);
        let db = format!(
            "{name}_{}_{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        );
        let mut c = sqlx::PgConnection::connect(&format!("{}/postgres", self.server))
            .await
            .unwrap();
        sqlx::query(&format!("CREATE DATABASE {db}"))
            .execute(&mut c)
            .await
            .unwrap();
        format!("{}/{db}", self.server)
    }
}

fn bin(name: &str) -> PathBuf {
    let dir = std::env::var_os("PAIRLAB_PG_BIN").map_or_else(
        || PathBuf::from("/usr/lib/postgresql/15/bin"),
        PathBuf::from,
    );
    dir.join(name)
}

/// The test run's PostgreSQL server, or `None` (with the reason printed) where none can start
/// outside CI.
pub fn server() -> Option<&'static Pg> {
    static S: OnceLock<Result<Pg, String>> = OnceLock::new();
    let s = S.get_or_init(|| {
        if let Ok(url) = std::env::var("PAIRLAB_TEST_DATABASE") {
            let server = url
                .strip_prefix("postgres://")
                .map(|_| url.trim_end_matches('/').to_string())
                .ok_or_else(|| format!("PAIRLAB_TEST_DATABASE={url}: not postgres://…"))?;
            return Ok(Pg { server });
        }
        start()
    });
    match s {
        Ok(s) => Some(s),
        Err(e) if std::env::var("CI").is_ok_and(|v| v == "true") => {
            panic!("the PostgreSQL test server could not start (CI=true: not a skip): {e}")
        }
        Err(e) => {
            eprintln!("SKIPPED: no PostgreSQL test server: {e}");
            None
        }
    }
}

/// The uid and gid the cluster runs as: `postgres` when we are root, else ourselves.
fn owner() -> Result<Option<(u32, u32)>, String> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return Ok(None);
    }
    let out = Command::new("id")
        .args(["-u", "postgres"])
        .output()
        .map_err(|e| e.to_string())?;
    let uid: u32 = String::from_utf8_lossy(&out.stdout)
        .trim()
        .parse()
        .map_err(|_| "no postgres user (install postgresql-15)".to_string())?;
    let out = Command::new("id")
        .args(["-g", "postgres"])
        .output()
        .map_err(|e| e.to_string())?;
    let gid: u32 = String::from_utf8_lossy(&out.stdout)
        .trim()
        .parse()
        .map_err(|_| "no postgres group".to_string())?;
    Ok(Some((uid, gid)))
}

fn as_owner(cmd: &mut Command, owner: Option<(u32, u32)>, die_with_parent: bool) {
    use std::os::unix::process::CommandExt;
    // SAFETY: only async-signal-safe calls (setgroups, setgid, setuid, prctl) between fork and
    // exec.
    unsafe {
        cmd.pre_exec(move || {
            if let Some((uid, gid)) = owner
                && (libc::setgroups(0, std::ptr::null()) != 0
                    || libc::setgid(gid) != 0
                    || libc::setuid(uid) != 0)
            {
                return Err(std::io::Error::last_os_error());
            }
            // After the uid change, which clears it.
            if die_with_parent {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            }
            Ok(())
        });
    }
}

fn start() -> Result<Pg, String> {
    if !bin("initdb").exists() {
        return Err(format!(
            "{} is missing: run scripts/setup.sh",
            bin("initdb").display()
        ));
    }
    let owner = owner()?;
    if let Ok(rd) = std::fs::read_dir(std::env::temp_dir()) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(pid) = name.strip_prefix("pairlab-pg-")
                && !Path::new("/proc").join(pid).exists()
            {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    let dir = std::env::temp_dir().join(format!("pairlab-pg-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    if let Some((uid, gid)) = owner {
        std::os::unix::fs::chown(&dir, Some(uid), Some(gid)).map_err(|e| e.to_string())?;
    }
    let data = dir.join("data");
    let mut init = Command::new(bin("initdb"));
    init.arg("-D")
        .arg(&data)
        .args(["-A", "trust", "-U", "pairlab", "-E", "UTF8", "--no-sync"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    as_owner(&mut init, owner, false);
    let out = init.output().map_err(|e| format!("initdb: {e}"))?;
    if !out.status.success() {
        return Err(format!("initdb: {}", String::from_utf8_lossy(&out.stderr)));
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map_err(|e| e.to_string())?
        .port();
    let mut cmd = Command::new(bin("postgres"));
    cmd.arg("-D")
        .arg(&data)
        .args(["-p", &port.to_string(), "-k"])
        .arg(&dir)
        .args([
            "-c",
            "listen_addresses=127.0.0.1",
            "-c",
            "max_connections=200",
        ])
        // A throwaway cluster: durability is the SQLite tests' business, speed is ours here.
        .args(["-c", "fsync=off", "-c", "synchronous_commit=off"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("postgres.log")).map_err(|e| e.to_string())?);
    as_owner(&mut cmd, owner, true);
    // PR_SET_PDEATHSIG fires when the spawning thread ends: spawn from one that never does.
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let r = cmd
            .spawn()
            .map(|_| ())
            .map_err(|e| format!("postgres: {e}"));
        let ok = r.is_ok();
        let _ = tx.send(r);
        if ok {
            loop {
                std::thread::park();
            }
        }
    });
    rx.recv().map_err(|e| e.to_string())??;
    let server = format!("postgres://pairlab@127.0.0.1:{port}");
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let ready = Command::new(bin("pg_isready"))
            .args(["-q", "-h", "127.0.0.1", "-p", &port.to_string()])
            .status()
            .map_err(|e| format!("pg_isready: {e}"))?;
        if ready.success() {
            return Ok(Pg { server });
        }
        if Instant::now() > deadline {
            return Err(format!(
                "postgres did not answer within 60 s; its log: {}",
                dir.join("postgres.log").display()
            ));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}
