//! Labeling-server load: the real `pairlab serve` (a separate process) on loopback, and this
//! process as the load generator: N concurrent labelers (default 100), each looping the
//! page's own calls — `POST /label/queue` once, then `POST /label/answer` for the pair on
//! screen, whose reply carries the next — over keep-alive connections. Prints label submissions/s and answer latency percentiles
//! against the targets (>= 2,000/s, p99 < 50 ms), then checks that the server holds every
//! acknowledged label (per labeler, through the API).
//!
//! The project: one real rendered Pusher pair whose trajectory and video objects every pair
//! of the benchmark shares (the database rows are all distinct; video bytes are not what is
//! measured). Run: `make bench-serve` (or `cargo run --release --bin bench_serve -- --help`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;

use pairlab::data::objects::Objects;
use pairlab::project::ingest::{AddPairs, prepare};
use pairlab::render::job::RenderChoice;
use pairlab::store::writer::WriterConfig;
use pairlab::store::{Store, auth, catalog};

struct Args {
    labelers: usize,
    seconds: f64,
    warmup: f64,
    pairs: usize,
    /// Slow clients held open during the run (each sends a header line a second and never
    /// finishes; reconnects when the server closes it).
    slowloris: usize,
    /// Keep the project's data directory (printed) for inspection after the run.
    keep: bool,
    /// The database (`--database URL`, e.g. a fresh `postgres://…` one); default: a SQLite
    /// file in the project's data dir.
    database: Option<String>,
}

fn args() -> Args {
    let mut a = Args {
        labelers: 100,
        seconds: 10.0,
        warmup: 2.0,
        pairs: 60_000,
        slowloris: 0,
        keep: false,
        database: None,
    };
    let v: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    while i < v.len() {
        let val = || v.get(i + 1).cloned().unwrap_or_default();
        if v[i] == "--keep" {
            a.keep = true;
            i += 1;
            continue;
        }
        match v[i].as_str() {
            "--labelers" => a.labelers = val().parse().expect("--labelers N"),
            "--seconds" => a.seconds = val().parse().expect("--seconds S"),
            "--warmup" => a.warmup = val().parse().expect("--warmup S"),
            "--pairs" => a.pairs = val().parse().expect("--pairs N"),
            "--slowloris" => a.slowloris = val().parse().expect("--slowloris N"),
            "--database" => a.database = Some(val()),
            _ => {
                eprintln!(
                    "usage: bench_serve [--labelers 100] [--seconds 10] [--warmup 2] [--pairs 60000] [--slowloris 0] [--keep] [--database URL]"
                );
                std::process::exit(2);
            }
        }
        i += 2;
    }
    a
}

/// A keep-alive HTTP/1.1 connection speaking just what this benchmark needs.
struct Conn {
    r: BufReader<TcpStream>,
}

impl Conn {
    async fn open(addr: &str) -> Conn {
        let s = TcpStream::connect(addr).await.expect("connect");
        s.set_nodelay(true).ok();
        Conn {
            r: BufReader::new(s),
        }
    }

    async fn request(
        &mut self,
        method: &str,
        path: &str,
        headers: &str,
        body: &str,
    ) -> (u16, Vec<u8>) {
        let req = format!(
            "{method} {path} HTTP/1.1\r\nHost: bench\r\n{headers}Content-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
            body.len()
        );
        self.r
            .get_mut()
            .write_all(req.as_bytes())
            .await
            .expect("write");
        let mut line = String::new();
        self.r.read_line(&mut line).await.expect("status line");
        let status: u16 = line
            .split(' ')
            .nth(1)
            .and_then(|s| s.parse().ok())
            .expect("status");
        let mut len = 0usize;
        loop {
            line.clear();
            self.r.read_line(&mut line).await.expect("header");
            let l = line.trim_end();
            if l.is_empty() {
                break;
            }
            if let Some((k, v)) = l.split_once(':')
                && k.eq_ignore_ascii_case("content-length")
            {
                len = v.trim().parse().expect("content-length");
            }
        }
        let mut body = vec![0u8; len];
        self.r.read_exact(&mut body).await.expect("body");
        (status, body)
    }
}

struct Outcome {
    /// (time since start, latency) of each acknowledged answer.
    answers: Vec<(Duration, Duration)>,
    queue_latency: Vec<Duration>,
    errors: usize,
}

async fn labeler(
    addr: String,
    cookie: String,
    csrf: String,
    start: Instant,
    until: Instant,
) -> Outcome {
    let mut c = Conn::open(&addr).await;
    let headers = format!("Cookie: pairlab_session={cookie}\r\nX-CSRF-Token: {csrf}\r\n");
    let mut out = Outcome {
        answers: Vec::new(),
        queue_latency: Vec::new(),
        errors: 0,
    };
    // The page's own loop: one queue call to start, then each answer's reply carries the
    // topped-up queue.
    let t = Instant::now();
    let (st, body) = c.request("POST", "/label/queue", &headers, "{}").await;
    out.queue_latency.push(t.elapsed());
    assert_eq!(st, 200, "{}", String::from_utf8_lossy(&body));
    let mut v: serde_json::Value = serde_json::from_slice(&body).expect("queue json");
    while Instant::now() < until {
        let Some(id) = v["assignments"][0]["id"].as_str() else {
            break; // nothing left
        };
        let body =
            format!(r#"{{"assignment":"{id}","choice":"left","key":"1","decision_ms":1500}}"#);
        let t = Instant::now();
        let (st, reply) = c.request("POST", "/label/answer", &headers, &body).await;
        if st == 200 {
            out.answers.push((t - start, t.elapsed()));
            v = serde_json::from_slice(&reply).expect("answer json");
        } else {
            out.errors += 1;
            let (_, body) = c.request("POST", "/label/queue", &headers, "{}").await;
            v = serde_json::from_slice(&body).expect("queue json");
        }
    }
    out
}

fn pct(v: &mut [Duration], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_unstable();
    let i = ((v.len() as f64 - 1.0) * p).round() as usize;
    v[i].as_secs_f64() * 1e3
}

fn pairlab_bin() -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    exe.with_file_name("pairlab")
}

async fn make_project(dir: &Path, a: &Args) -> (Vec<(String, String)>, String) {
    let rollouts = dir.join("pair.jsonl");
    let st = Command::new(pairlab_bin())
        .args([
            "rollout",
            "--env",
            "Pusher-v5",
            "--episodes",
            "2",
            "--group",
            "2",
            "--out",
        ])
        .arg(&rollouts)
        .stdout(Stdio::null())
        .status()
        .expect("pairlab rollout (build it first: cargo build --release)");
    assert!(st.success());
    let data = dir.join("data");
    let objects = Objects::open(&data).unwrap();
    let mut batch = prepare(
        &objects,
        &AddPairs {
            trajectories: rollouts,
            labels_per_pair: 1,
            render: true,
            render_choice: RenderChoice::default(),
            threads: 2,
            gold_fraction: 0.0,
            repeat_fraction: 0.0,
            seed: 0,
            score: Default::default(),
            segment: None,
            project_id: 1,
            project_env: None,
            filter: Default::default(),
        },
        &|_| {},
    )
    .unwrap();
    let (ta, tb) = (batch.trajectories[0].clone(), batch.trajectories[1].clone());
    let p0 = batch.pairs[0].clone();
    batch.trajectories.clear();
    batch.pairs.clear();
    for k in 0..a.pairs {
        batch.trajectories.push(ta.clone());
        batch.trajectories.push(tb.clone());
        batch.pairs.push(pairlab::store::catalog::NewPair {
            a: 2 * k,
            b: 2 * k + 1,
            ..p0.clone()
        });
    }
    let db = a
        .database
        .clone()
        .unwrap_or_else(|| data.join("pairlab.sqlite").display().to_string());
    let store = Store::open(&db, WriterConfig::default()).await.unwrap();
    catalog::add_batch(&store.write, &batch).await.unwrap();
    let mut sessions = Vec::new();
    for i in 0..a.labelers {
        let made = auth::create_labeler(
            &store.write,
            &format!("bench-{i:03}"),
            auth::INVITE_TTL_MS,
            1,
        )
        .await
        .unwrap();
        let (secret, s) = auth::open_session(&store.write, &made.invite, 3_600_000)
            .await
            .unwrap()
            .unwrap();
        sessions.push((secret, s.csrf));
    }
    store.write.close().await;
    store.read.close().await;
    (sessions, data.display().to_string())
}

#[tokio::main]
async fn main() {
    let a = args();
    let tmp = tempfile::tempdir().unwrap();
    // The guard removes the directory at the end unless --keep.
    let (_guard, root) = if a.keep {
        let kept = tmp.keep();
        eprintln!("keeping the project in {}", kept.display());
        (None, kept)
    } else {
        let p = tmp.path().to_path_buf();
        (Some(tmp), p)
    };
    eprintln!(
        "making a project with {} pairs and {} labelers…",
        a.pairs, a.labelers
    );
    let (sessions, data) = make_project(&root, &a).await;
    let admin = "bench-admin-token-0123456789";
    let mut server = Command::new(pairlab_bin())
        .args([
            "serve",
            "--bind",
            "127.0.0.1:0",
            "--data",
            &data,
            "--admin-token",
            admin,
            // No job workers: nothing else polls the database during the measurement.
            "--workers",
            "0",
        ])
        .args(a.database.iter().flat_map(|d| ["--database", d.as_str()]))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("pairlab serve");
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(server.stdout.take().unwrap()));
    let addr = loop {
        let l = lines.next().expect("server output").unwrap();
        if let Some(u) = l.strip_prefix("listening on http://") {
            break u.trim().to_string();
        }
    };
    std::thread::spawn(move || for _ in lines {});

    let start = Instant::now();
    let until = start + Duration::from_secs_f64(a.warmup + a.seconds);
    let (loris_open, loris_closed) = (
        std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0)),
        std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0)),
    );
    for _ in 0..a.slowloris {
        let (addr, open, closed) = (addr.clone(), loris_open.clone(), loris_closed.clone());
        tokio::spawn(slow_client(addr, until, open, closed));
    }
    if a.slowloris > 0 {
        // The slow clients are in place before the labelers start.
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    let tasks: Vec<_> = sessions
        .iter()
        .map(|(c, x)| tokio::spawn(labeler(addr.clone(), c.clone(), x.clone(), start, until)))
        .collect();
    let mut outcomes = Vec::new();
    for t in tasks {
        outcomes.push(t.await.unwrap());
    }
    let warm = Duration::from_secs_f64(a.warmup);
    let mut lat: Vec<Duration> = outcomes
        .iter()
        .flat_map(|o| {
            o.answers
                .iter()
                .filter(|(at, _)| *at >= warm)
                .map(|(_, l)| *l)
        })
        .collect();
    let mut qlat: Vec<Duration> = outcomes
        .iter()
        .flat_map(|o| o.queue_latency.clone())
        .collect();
    // BENCH_TIMELINE=1: latency per quarter second (the tail comes in bursts, docs/perf.md).
    if std::env::var_os("BENCH_TIMELINE").is_some() {
        let mut by_sec: std::collections::BTreeMap<u64, Vec<Duration>> = Default::default();
        for o in &outcomes {
            for (at, l) in &o.answers {
                by_sec
                    .entry((at.as_secs_f64() * 4.0) as u64)
                    .or_default()
                    .push(*l);
            }
        }
        for (s, mut v) in by_sec {
            let n = v.len();
            eprintln!(
                "t={:.2}s n={n} p50={:.1} p99={:.1} max={:.1}",
                s as f64 / 4.0,
                pct(&mut v, 0.5),
                pct(&mut v, 0.99),
                pct(&mut v, 1.0)
            );
        }
    }
    let measured = lat.len();
    let acked: usize = outcomes.iter().map(|o| o.answers.len()).sum();
    let errors: usize = outcomes.iter().map(|o| o.errors).sum();
    let rate = measured as f64 / a.seconds;
    let (p50, p99) = (pct(&mut lat, 0.5), pct(&mut lat, 0.99));
    println!(
        "labelers {} · measured {:.0} s after {:.0} s warm-up · {} answers acknowledged in all, {} errors",
        a.labelers, a.seconds, a.warmup, acked, errors
    );
    println!(
        "submissions/s {rate:.0} (target >= 2000: ratio {:.2}) · answer latency p50 {p50:.1} ms, p99 {p99:.1} ms (target < 50: ratio {:.2}) · queue p99 {:.1} ms",
        rate / 2000.0,
        p99 / 50.0,
        pct(&mut qlat, 0.99)
    );

    if a.slowloris > 0 {
        println!(
            "slowloris: {} slow clients, {} connections opened in all, {} closed by the server",
            a.slowloris,
            loris_open.load(std::sync::atomic::Ordering::Relaxed),
            loris_closed.load(std::sync::atomic::Ordering::Relaxed)
        );
    }

    // Zero lost: the server's labels, per labeler, equal what it acknowledged.
    let mut c = Conn::open(&addr).await;
    let mut labels: Vec<serde_json::Value> = Vec::new();
    let mut after = 0;
    loop {
        let (s, body) = c
            .request(
                "GET",
                &format!("/api/v1/labels?limit=1000&after={after}"),
                &format!("Authorization: Bearer {admin}\r\n"),
                "",
            )
            .await;
        assert_eq!(s, 200);
        let page: serde_json::Value = serde_json::from_slice(&body).unwrap();
        labels.extend(page["items"].as_array().unwrap().iter().cloned());
        match page["next_after"].as_i64() {
            Some(n) => after = n,
            None => break,
        }
    }
    let mut per: HashMap<String, usize> = HashMap::new();
    for l in &labels {
        *per.entry(l["labeler"].as_str().unwrap().to_string())
            .or_default() += 1;
    }
    let mismatched = outcomes
        .iter()
        .enumerate()
        .filter(|(i, o)| per.get(&format!("bench-{i:03}")).copied().unwrap_or(0) != o.answers.len())
        .count();
    println!(
        "stored labels {} for {} acknowledged; labelers whose count differs: {mismatched} -> {}",
        labels.len(),
        acked,
        if labels.len() == acked && mismatched == 0 {
            "zero lost"
        } else {
            "LOST OR EXTRA LABELS"
        }
    );
    let _ = server.kill();
    let _ = server.wait();
    if labels.len() != acked || mismatched != 0 {
        std::process::exit(1);
    }
}

/// One slow client until `until`: sends a request line and then a header line a second, never
/// the blank line that ends the headers; when the server closes the connection, opens another.
async fn slow_client(
    addr: String,
    until: Instant,
    open: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    closed: std::sync::Arc<std::sync::atomic::AtomicUsize>,
) {
    use std::sync::atomic::Ordering::Relaxed;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    while Instant::now() < until {
        let Ok(mut s) = tokio::net::TcpStream::connect(&addr).await else {
            tokio::time::sleep(Duration::from_millis(100)).await;
            continue;
        };
        open.fetch_add(1, Relaxed);
        if s.write_all(b"GET / HTTP/1.1\r\nhost: x\r\n").await.is_err() {
            closed.fetch_add(1, Relaxed);
            continue;
        }
        let mut buf = [0u8; 512];
        loop {
            if Instant::now() >= until {
                return;
            }
            tokio::select! {
                r = s.read(&mut buf) => {
                    if matches!(r, Ok(0) | Err(_)) {
                        closed.fetch_add(1, Relaxed);
                        break;
                    }
                }
                _ = tokio::time::sleep(Duration::from_secs(1)) => {
                    if s.write_all(b"x-slow: 1\r\n").await.is_err() {
                        closed.fetch_add(1, Relaxed);
                        break;
                    }
                }
            }
        }
    }
}
