//! Issue 31, item 5: memory bounded everywhere a request can grow it. The real server, started
//! inside a memory cgroup of its own (cgroup v2 where this machine delegates the memory
//! controller, else cgroup v1's memory hierarchy; the test says which it used), takes eight
//! large uploads at once and lives, its peak RSS growing by far less than what was sent; the
//! upload room is capped server-wide (503 with Retry-After); a refused or timed-out upload
//! keeps nothing; job limits follow the cgroup's memory, and every network size is estimated.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::common::*;
use serde_json::json;

/// A memory cgroup made for one test, removed when dropped (after the server in it is gone).
struct Cgroup {
    dir: PathBuf,
    /// "cgroup v2" or "cgroup v1".
    kind: &'static str,
}

impl Drop for Cgroup {
    fn drop(&mut self) {
        for _ in 0..50 {
            if std::fs::remove_dir(&self.dir).is_ok() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// A fresh memory cgroup limited to `bytes`, under this process's own (v2 first, then v1);
/// `None` where neither can be made here (not root, no memory controller).
fn memory_cgroup(bytes: u64) -> Option<Cgroup> {
    let cgroups = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    let mountinfo = std::fs::read_to_string("/proc/self/mountinfo").ok()?;
    let mount = |v2: bool| {
        mountinfo.lines().find_map(|l| {
            let (m, fs) = l.split_once(" - ")?;
            let mut f = fs.split_whitespace();
            let (fstype, _, opts) = (f.next()?, f.next()?, f.next().unwrap_or(""));
            let ours = if v2 {
                fstype == "cgroup2"
            } else {
                fstype == "cgroup" && opts.split(',').any(|o| o == "memory")
            };
            ours.then(|| PathBuf::from(m.split_whitespace().nth(4).unwrap()))
        })
    };
    let name = format!("pairlab-test-{}-{}", std::process::id(), rand_suffix());
    for (v2, kind, limit_file) in [
        (true, "cgroup v2", "memory.max"),
        (false, "cgroup v1", "memory.limit_in_bytes"),
    ] {
        let Some(line) = cgroups.lines().find(|l| {
            let mut p = l.splitn(3, ':');
            let c = p.nth(1).unwrap_or("-");
            if v2 {
                c.is_empty()
            } else {
                c.split(',').any(|c| c == "memory")
            }
        }) else {
            continue;
        };
        let Some(root) = mount(v2) else { continue };
        let own = line.splitn(3, ':').nth(2).unwrap_or("/");
        let dir = root.join(own.trim_start_matches('/')).join(&name);
        if std::fs::create_dir(&dir).is_err() {
            continue;
        }
        let cg = Cgroup { dir, kind };
        if std::fs::write(cg.dir.join(limit_file), bytes.to_string()).is_ok() {
            // No swap to move the excess to, where the knob exists.
            let _ = std::fs::write(cg.dir.join("memory.swap.max"), "0");
            let _ = std::fs::write(
                cg.dir.join("memory.memsw.limit_in_bytes"),
                bytes.to_string(),
            );
            return Some(cg);
        }
    }
    None
}

fn rand_suffix() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos() as u64
}

/// The real server, started inside `cgroup` (when given) by a shell that moves itself there and
/// then execs the binary, so that everything the server allocates is charged to it.
fn start_in(cgroup: Option<&Cgroup>, data: &Path, extra: &[&str]) -> Server {
    let cmd = match cgroup {
        Some(cg) => {
            let mut c = Command::new("sh");
            c.arg("-c")
                .arg(r#"echo $$ > "$0" && exec "$@""#)
                .arg(cg.dir.join("cgroup.procs"))
                .arg(env!("CARGO_BIN_EXE_pairlab"));
            c
        }
        None => Command::new(env!("CARGO_BIN_EXE_pairlab")),
    };
    start_command(cmd, data, extra)
}

/// `VmHWM` (peak resident set) of process `pid`, in bytes.
fn peak_rss(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: u64 = s
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap();
    kb * 1024
}

/// A valid trajectory file of about `mib` MiB: the template's rollouts, repeated.
fn large_file(mib: usize) -> Vec<u8> {
    let one = std::fs::read(template_rollouts()).unwrap();
    let mut out = Vec::with_capacity((mib << 20) + one.len());
    while out.len() < mib << 20 {
        out.extend_from_slice(&one);
    }
    out
}

async fn upload(
    base: &str,
    name: &str,
    body: bytes::Bytes,
) -> Result<(u16, serde_json::Value), String> {
    let r = client()
        .post(format!("{base}/api/v1/uploads/trajectories?name={name}"))
        .bearer_auth(ADMIN)
        .body(body)
        .send()
        .await
        .map_err(|e| format!("{e:?}"))?;
    Ok(json(r).await)
}

const LIMIT: u64 = 640 << 20;

#[tokio::test(flavor = "multi_thread")]
async fn parallel_large_uploads_under_a_memory_limit_leave_the_server_serving() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let cgroup = memory_cgroup(LIMIT);
    match &cgroup {
        Some(cg) => eprintln!(
            "the server runs in a {} MiB {} ({})",
            LIMIT >> 20,
            cg.kind,
            cg.dir.display()
        ),
        None => eprintln!("no memory cgroup can be made here: checking the server's peak RSS only"),
    }
    let server = start_in(cgroup.as_ref(), &data, &[]);
    let b = server.base.clone();
    let pid = server.child.id();

    // Job limits read the cgroup: 2,000 Pusher pairs plan ~0.5 GB, which the host has many
    // times over but a job may not plan in a 640 MiB cgroup.
    if cgroup.is_some() {
        let (s, v) = api_post(
            &b,
            "/api/v1/jobs",
            json!({"kind": "generate_pairs", "params": {"env": "Pusher-v5", "pairs": 2000, "render": false}}),
        )
        .await;
        assert_eq!(s, 422, "{v}");
        let msg = v["error"]["message"].as_str().unwrap();
        assert!(msg.contains("the server's memory cgroup has"), "{msg}");
    }

    let body = bytes::Bytes::from(large_file(128));
    let sent = 8 * body.len() as u64;
    // Peak RSS from here on.
    std::fs::write(format!("/proc/{pid}/clear_refs"), "5").unwrap();
    let before = peak_rss(pid);
    let t0 = Instant::now();
    let uploads: Vec<_> = (0..8)
        .map(|i| {
            let (b, body) = (b.clone(), body.clone());
            tokio::spawn(async move {
                loop {
                    let r = upload(&b, &format!("big-{i}.jsonl"), body.clone()).await;
                    // Over the upload room: told to come back (the cap is 1 GiB, 8 x 128 MiB
                    // fits, so this is rare), and does.
                    if let Ok((503, v)) = &r {
                        assert_eq!(v["error"]["code"], "uploads_busy", "{v}");
                        tokio::time::sleep(Duration::from_secs(1)).await;
                        continue;
                    }
                    return r;
                }
            })
        })
        .collect();
    // The server answers while they run.
    let mut answered = 0;
    while !uploads.iter().all(|u| u.is_finished()) && t0.elapsed() < Duration::from_secs(240) {
        if let Ok(r) = client().get(format!("{b}/")).send().await {
            answered += (r.status().as_u16() < 500) as usize;
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    let mut results = Vec::new();
    for u in uploads {
        results.push(u.await.unwrap());
    }
    let mut server = server;
    let exited = server.child.try_wait().unwrap();
    assert!(
        exited.is_none(),
        "the server died: {exited:?}; uploads: {results:?}"
    );
    for r in &results {
        let (s, v) = r.as_ref().unwrap();
        assert_eq!(*s, 201, "{v}");
    }
    let growth = peak_rss(pid).saturating_sub(before);
    eprintln!(
        "8 uploads of {} MiB in {:.1} s: peak RSS grew {} MiB; the server answered {answered} requests meanwhile",
        body.len() >> 20,
        t0.elapsed().as_secs_f64(),
        growth >> 20
    );
    assert!(answered > 0, "the server did not answer while uploads ran");
    assert!(
        growth < 200 << 20,
        "peak RSS grew {} MiB for {} MiB sent",
        growth >> 20,
        sent >> 20
    );
    let r = client().get(format!("{b}/")).send().await.unwrap();
    assert!(r.status().as_u16() < 500);
}

/// Reads an HTTP/1.1 response head from `s` (up to the blank line), `secs` at most.
fn read_head(s: &mut std::net::TcpStream, secs: u64) -> String {
    s.set_read_timeout(Some(Duration::from_secs(secs))).unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 1024];
    while !got.windows(4).any(|w| w == b"\r\n\r\n") {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => got.extend_from_slice(&buf[..n]),
        }
    }
    String::from_utf8_lossy(&got).to_string()
}

#[tokio::test(flavor = "multi_thread")]
async fn the_upload_room_is_capped_server_wide() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let addr = server.base.trim_start_matches("http://").to_string();
    let head = |len: usize| {
        format!(
            "POST /api/v1/uploads/trajectories?name=x.jsonl HTTP/1.1\r\nhost: x\r\nauthorization: Bearer {ADMIN}\r\ncontent-length: {len}\r\n\r\n"
        )
    };
    // Two uploads of 512 MiB that never finish hold the whole 1 GiB of upload room.
    let mut hogs: Vec<std::net::TcpStream> = (0..2)
        .map(|_| {
            let mut s = std::net::TcpStream::connect(&addr).unwrap();
            s.write_all(head(512 << 20).as_bytes()).unwrap();
            s.write_all(b"{\"env_id\"").unwrap();
            s
        })
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    // A third waits for room, then is told to come back, before it sends its body.
    let t0 = Instant::now();
    let mut third = std::net::TcpStream::connect(&addr).unwrap();
    third.write_all(head(1 << 20).as_bytes()).unwrap();
    let answer = read_head(&mut third, 30);
    let waited = t0.elapsed();
    assert!(answer.starts_with("HTTP/1.1 503"), "{answer:?}");
    assert!(
        answer.to_ascii_lowercase().contains("retry-after: 5"),
        "{answer}"
    );
    assert!(
        waited >= Duration::from_secs(9),
        "answered after {waited:?}"
    );
    // Labelers and other requests are not held up meanwhile.
    let (s, _) = api_get(&server.base, "/api/v1/jobs").await;
    assert_eq!(s, 200);
    // The hogs leave: their room comes back, and an upload is taken.
    for s in &mut hogs {
        s.shutdown(std::net::Shutdown::Both).unwrap();
    }
    drop(hogs);
    std::thread::sleep(Duration::from_millis(500));
    let (s, v) = upload(
        &server.base,
        "after.jsonl",
        bytes::Bytes::from(std::fs::read(template_rollouts()).unwrap()),
    )
    .await
    .unwrap();
    assert_eq!(s, 201, "{v}");
    let files: Vec<_> = std::fs::read_dir(server.data.join("uploads"))
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(files.len(), 1, "only the finished upload: {files:?}");
}

/// An upload the request timeout cuts off while it is checked keeps nothing: neither a file nor
/// an artifact appears afterwards (the check used to go on and keep the file, unrecorded). A
/// Parquet file, so that its body arrives well within the timeout and its check does not.
#[tokio::test(flavor = "multi_thread")]
async fn an_upload_cut_off_by_the_request_timeout_keeps_nothing() {
    use pairlab::data::trajectory::{TrajectoryWriter, read_file};
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &["--request-timeout-secs", "1"]);
    let file = dir.path().join("many.parquet");
    let ts = read_file(&template_rollouts()).unwrap();
    let mut w = TrajectoryWriter::create(&file).unwrap();
    for _ in 0..1_500 {
        for t in &ts {
            w.write(t).unwrap();
        }
    }
    w.finish().unwrap();
    let body = bytes::Bytes::from(std::fs::read(&file).unwrap());
    let t0 = Instant::now();
    let (s, v) = upload(&server.base, "slow.parquet", body).await.unwrap();
    assert_eq!(s, 408, "{v} after {:?}", t0.elapsed());
    // Long enough for the check that was cut off to have finished.
    tokio::time::sleep(Duration::from_secs(10)).await;
    let left: Vec<_> = std::fs::read_dir(server.data.join("uploads"))
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
    let (_, arts) = api_get(&server.base, "/api/v1/artifacts").await;
    assert_eq!(arts, json!([]));
}

/// Every network size a job takes is estimated: `hidden [1000000, 1000000]` is refused by its
/// range, widths in range but too large for this machine by the memory they would take.
#[tokio::test(flavor = "multi_thread")]
async fn every_network_size_a_job_takes_is_estimated() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let b = &server.base;
    let demos = template_rollouts();
    for (kind, params, want) in [
        (
            "train_bc",
            json!({"data": demos, "hidden": [1_000_000, 1_000_000]}),
            "hidden must be 1 to 65536, got 1000000",
        ),
        (
            "train_bc",
            json!({"data": demos, "arch": "gru", "gru_hidden": 1_000_000}),
            "gru_hidden must be 1 to 65536, got 1000000",
        ),
        (
            "train_bc",
            json!({"data": demos, "hidden": [65_536, 65_536, 65_536, 65_536]}),
            "train_bc's network (hidden [65536, 65536, 65536, 65536]) would hold about",
        ),
        (
            "train_ppo",
            json!({"env": "Pusher-v5", "hidden": [65_536, 65_536, 65_536]}),
            "train_ppo's networks (hidden [65536, 65536, 65536]) would hold about",
        ),
        (
            "train_sac",
            json!({"env": "Pusher-v5", "run": "r1", "hidden": [1_000_000]}),
            "hidden must be 1 to 65536, got 1000000",
        ),
    ] {
        let (s, v) = api_post(b, "/api/v1/jobs", json!({"kind": kind, "params": params})).await;
        assert_eq!(s, 422, "{kind} {params}: {v}");
        let msg = v["error"]["message"].as_str().unwrap();
        assert!(msg.contains(want), "{kind}: {msg}");
    }
    let (_, jobs) = api_get(b, "/api/v1/jobs").await;
    assert!(jobs.to_string().matches("\"id\"").count() == 0, "{jobs}");
}
