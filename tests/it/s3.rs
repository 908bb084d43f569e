//! A real S3-compatible server for the object-store tests: SeaweedFS's `weed mini` (installed
//! by scripts/setup.sh into .deps/bin), started once per test run under a temp dir, bound to
//! 127.0.0.1 on ports chosen here, with S3 signatures enforced (it refuses anonymous
//! requests). `PAIRLAB_TEST_OBJECTS=s3://bucket` with the `AWS_*` variables points the tests at
//! another server instead. Under `CI=true` a server that cannot start fails the test; elsewhere
//! the test says it skipped.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use pairlab::data::objects::S3Settings;

pub struct S3 {
    pub endpoint: String,
    pub bucket: String,
    pub access_key_id: String,
    pub secret_access_key: String,
}

impl S3 {
    pub fn settings(&self) -> S3Settings {
        S3Settings {
            endpoint: Some(self.endpoint.clone()),
            region: Some("us-east-1".into()),
            access_key_id: Some(self.access_key_id.clone()),
            secret_access_key: Some(self.secret_access_key.clone()),
        }
    }

    /// The `AWS_*` variables a `pairlab` process reaches the bucket with.
    pub fn env(&self) -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ENDPOINT_URL", self.endpoint.clone()),
            ("AWS_REGION", "us-east-1".into()),
            ("AWS_ACCESS_KEY_ID", self.access_key_id.clone()),
            ("AWS_SECRET_ACCESS_KEY", self.secret_access_key.clone()),
        ]
    }

    /// `s3://bucket/prefix`, a prefix of the test's own.
    pub fn url(&self, prefix: &str) -> String {
        format!("s3://{}/{prefix}", self.bucket)
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn weed() -> PathBuf {
    std::env::var_os("PAIRLAB_WEED").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".deps/bin/weed"),
        PathBuf::from,
    )
}

/// The test run's S3 server, or `None` (with the reason printed) where none can start outside
/// CI.
pub fn server() -> Option<&'static S3> {
    static S: OnceLock<Result<S3, String>> = OnceLock::new();
    let s = S.get_or_init(|| {
        if let Ok(url) = std::env::var("PAIRLAB_TEST_OBJECTS") {
            let bucket = url
                .strip_prefix("s3://")
                .map(|b| b.trim_end_matches('/').to_string())
                .ok_or_else(|| format!("PAIRLAB_TEST_OBJECTS={url}: not s3://bucket"))?;
            let var = |k: &str| std::env::var(k).map_err(|_| format!("{k} is not set"));
            return Ok(S3 {
                endpoint: var("AWS_ENDPOINT_URL")?,
                bucket,
                access_key_id: var("AWS_ACCESS_KEY_ID")?,
                secret_access_key: var("AWS_SECRET_ACCESS_KEY")?,
            });
        }
        start_weed()
    });
    match s {
        Ok(s) => Some(s),
        Err(e) if std::env::var("CI").is_ok_and(|v| v == "true") => {
            panic!("the S3 test server could not start (CI=true: not a skip): {e}")
        }
        Err(e) => {
            eprintln!("SKIPPED: no S3 test server: {e}");
            None
        }
    }
}

fn start_weed() -> Result<S3, String> {
    let bin = weed();
    if !bin.exists() {
        return Err(format!(
            "{} is missing: run scripts/setup.sh",
            bin.display()
        ));
    }
    // Earlier runs' folders whose test process is gone.
    if let Ok(rd) = std::fs::read_dir(std::env::temp_dir()) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(pid) = name.strip_prefix("pairlab-weed-")
                && !Path::new("/proc").join(pid).exists()
            {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    let dir = std::env::temp_dir().join(format!("pairlab-weed-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let s3_port = free_port();
    let s = S3 {
        endpoint: format!("http://127.0.0.1:{s3_port}"),
        bucket: "pairlab-test".into(),
        access_key_id: "pairlabtestkey".into(),
        secret_access_key: format!("pairlab-test-secret-{}", std::process::id()),
    };
    let mut cmd = Command::new(&bin);
    cmd.arg("mini")
        .arg(format!("-dir={}", dir.display()))
        .args([
            "-ip=127.0.0.1",
            "-ip.bind=127.0.0.1",
            "-master.telemetry=false",
        ])
        .args([
            "-admin.ui=false",
            "-webdav=false",
            "-s3.port.iceberg=0",
            "-s3.port.lance=0",
        ])
        .arg(format!("-s3.port={s3_port}"))
        .arg(format!("-bucket={}", s.bucket));
    for flag in [
        "master.port",
        "master.port.grpc",
        "volume.port",
        "volume.port.grpc",
        "filer.port",
        "filer.port.grpc",
        "s3.port.grpc",
        "admin.port",
        "admin.port.grpc",
        "debug.port",
        "metricsPort",
    ] {
        cmd.arg(format!("-{flag}={}", free_port()));
    }
    // Its log (it retries an admin connection it never needs, loudly) stays in its folder.
    let log = std::fs::File::create(dir.join("weed.log")).map_err(|e| e.to_string())?;
    cmd.env("AWS_ACCESS_KEY_ID", &s.access_key_id)
        .env("AWS_SECRET_ACCESS_KEY", &s.secret_access_key)
        .stdin(Stdio::null())
        .stdout(log.try_clone().map_err(|e| e.to_string())?)
        .stderr(log);
    // The server dies with the test process: PR_SET_PDEATHSIG fires when the spawning thread
    // ends, so it is spawned from a thread that lives as long as the process.
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        use std::os::unix::process::CommandExt;
        // SAFETY: prctl is async-signal-safe and touches nothing of the parent's.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                Ok(())
            });
        }
        let r = cmd.spawn().map_err(|e| e.to_string());
        let ok = r.is_ok();
        let _ = tx.send(r.map(|_| ()));
        if ok {
            loop {
                std::thread::park();
            }
        }
    });
    rx.recv().map_err(|e| e.to_string())??;
    // Ready when the bucket answers a signed listing.
    let deadline = Instant::now() + Duration::from_secs(60);
    let root = dir.join("probe");
    loop {
        match pairlab::data::objects::Objects::open_s3(&root, &s.bucket, "", &s.settings()) {
            Ok(_) => return Ok(s),
            Err(e) if Instant::now() > deadline => {
                return Err(format!(
                    "weed mini did not answer within 60 s ({e}); its log: {}",
                    dir.join("weed.log").display()
                ));
            }
            Err(_) => std::thread::sleep(Duration::from_millis(300)),
        }
    }
}
