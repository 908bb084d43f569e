//! Shared by the tests: running the real binary (`pairlab`, `ok`); a small rendered Pusher project made once with the real binary,
//! copied per test; the real `pairlab serve` on an ephemeral port; labeler and API clients.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;

use serde_json::Value;

pub const ADMIN: &str = "test-admin-token-0123456789";

pub fn pairlab(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pairlab"))
        .args(args)
        .output()
        .unwrap()
}

pub fn ok(o: std::process::Output) -> String {
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Pairs in the template project.
pub const PAIRS: usize = 4;

/// A data dir with PAIRS rendered random-policy Pusher pairs (made once per test run).
fn template() -> &'static Path {
    static T: OnceLock<PathBuf> = OnceLock::new();
    T.get_or_init(|| {
        let dir =
            std::env::temp_dir().join(format!("pairlab-server-template-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let rollouts = dir.join("pairs.jsonl");
        ok(pairlab(&[
            "rollout",
            "--env",
            "Pusher-v5",
            "--episodes",
            &(2 * PAIRS).to_string(),
            "--group",
            "2",
            "--seed",
            "11",
            "--out",
            rollouts.to_str().unwrap(),
        ]));
        let data = dir.join("data");
        add_pairs(&data, None, &rollouts, 2, "0.25");
        data
    })
}

/// `pairlab pairs add` of `rollouts` into `data` (on `database`, else the data dir's SQLite
/// file): `labels` per pair, that fraction gold, no repeats.
pub fn add_pairs(data: &Path, database: Option<&str>, rollouts: &Path, labels: u32, gold: &str) {
    let o = Command::new(env!("CARGO_BIN_EXE_pairlab"))
        .args(["pairs", "add", "--data"])
        .arg(data)
        .args(database_flags(database))
        .arg("--trajectories")
        .arg(rollouts)
        .args(["--labels-per-pair", &labels.to_string()])
        .args(["--gold-fraction", gold, "--repeat-fraction", "0"])
        .output()
        .unwrap();
    ok(o);
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dest = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dest);
        } else {
            std::fs::copy(e.path(), dest).unwrap();
        }
    }
}

/// The rollout file the template project was made from (PAIRS pairs, lines 2k and 2k+1).
/// An untrained Humanoid policy (a 16-unit MLP, seed 3), saved in `dir/net`: it falls within a
/// few dozen steps from every start.
pub fn untrained_humanoid(dir: &Path) -> PathBuf {
    let net = dir.join("net");
    pairlab::policy::GaussianMlp::new(
        pairlab::sim::EnvSpec::new(pairlab::sim::EnvId::HumanoidV5),
        &[16],
        -1.0,
        3,
    )
    .unwrap()
    .save(&net)
    .unwrap();
    net
}

/// An untrained Pusher policy (a 16-unit MLP, seed 3), saved in `dir/policy`.
pub fn untrained_pusher(dir: &Path) -> PathBuf {
    let policy = dir.join("policy");
    pairlab::policy::GaussianMlp::new(
        pairlab::sim::EnvSpec::new(pairlab::sim::EnvId::PusherV5),
        &[16],
        -1.0,
        3,
    )
    .unwrap()
    .save(&policy)
    .unwrap();
    policy
}

pub fn template_rollouts() -> PathBuf {
    template().parent().unwrap().join("pairs.jsonl")
}

/// A fresh copy of the template project.
pub fn project(dir: &Path) -> PathBuf {
    let data = dir.join("data");
    copy_dir(template(), &data);
    data
}

/// The template project's pairs in a fresh data dir on `database` (`None`: a copy of the
/// template, on its SQLite file; a PostgreSQL URL: `pairs add` from the template's rollouts,
/// with the template's settings). Pass `--database` flags from [`database_flags`].
pub fn project_on(dir: &Path, database: Option<&str>) -> PathBuf {
    let Some(url) = database else {
        return project(dir);
    };
    let data = dir.join("data");
    add_pairs(&data, Some(url), &template_rollouts(), 2, "0.25");
    data
}

/// `--database URL` where a test runs on another database than the data dir's SQLite file.
pub fn database_flags(database: Option<&str>) -> Vec<&str> {
    database.map_or_else(Vec::new, |u| vec!["--database", u])
}

/// The real server, killed when dropped.
pub struct Server {
    pub child: Child,
    pub base: String,
    pub data: PathBuf,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn start(data: &Path, extra: &[&str]) -> Server {
    start_command(Command::new(env!("CARGO_BIN_EXE_pairlab")), data, extra)
}

/// [`start`] through `cmd`: the `pairlab` binary (with an environment of its own), or a
/// command that execs it (into a cgroup, say); `serve` and its flags are appended.
pub fn start_command(mut cmd: Command, data: &Path, extra: &[&str]) -> Server {
    let mut child = cmd
        .args(["serve", "--bind", "127.0.0.1:0", "--data"])
        .arg(data)
        .args(["--admin-token", ADMIN])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let base = loop {
        let line = lines
            .next()
            .expect("the server exited before listening")
            .unwrap();
        if let Some(url) = line.strip_prefix("listening on ") {
            break url.trim().to_string();
        }
    };
    // Keep draining stdout so the server never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    Server {
        child,
        base,
        data: data.to_path_buf(),
    }
}

pub fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap()
}

pub async fn json(r: reqwest::Response) -> (u16, Value) {
    let status = r.status().as_u16();
    let text = r.text().await.unwrap();
    let v = serde_json::from_str(&text).unwrap_or(Value::String(text));
    (status, v)
}

pub async fn api_get(base: &str, path: &str) -> (u16, Value) {
    json(
        client()
            .get(format!("{base}{path}"))
            .bearer_auth(ADMIN)
            .send()
            .await
            .unwrap(),
    )
    .await
}

/// Polls a job until it leaves queued/running (or `secs` pass); returns its last state.
pub async fn wait_job(base: &str, id: i64, secs: u64) -> Value {
    let t0 = std::time::Instant::now();
    loop {
        let (s, v) = api_get(base, &format!("/api/v1/jobs/{id}")).await;
        assert_eq!(s, 200, "{v}");
        let state = v["job"]["state"].as_str().unwrap().to_string();
        if (state != "queued" && state != "running") || t0.elapsed().as_secs() > secs {
            return v;
        }
        tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    }
}

pub async fn api_post(base: &str, path: &str, body: Value) -> (u16, Value) {
    api_send(client().post(format!("{base}{path}")), body).await
}

pub async fn api_patch(base: &str, path: &str, body: Value) -> (u16, Value) {
    api_send(client().patch(format!("{base}{path}")), body).await
}

async fn api_send(r: reqwest::RequestBuilder, body: Value) -> (u16, Value) {
    json(r.bearer_auth(ADMIN).json(&body).send().await.unwrap()).await
}

/// Creates a labeler through the API; returns the invite path.
pub async fn new_labeler(base: &str, name: &str) -> String {
    let (s, v) = api_post(
        base,
        "/api/v1/labelers",
        serde_json::json!({ "name": name }),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    v["invite_path"].as_str().unwrap().to_string()
}

/// Checks `body` against the schema the OpenAPI document `doc` gives for `method path`
/// answering `status` (or its `4XX`/`5XX` range) with `content_type`.
pub fn validates(
    doc: &Value,
    method: &str,
    path: &str,
    status: u16,
    content_type: &str,
    body: &Value,
) {
    let responses = &doc["paths"][path][method]["responses"];
    let code = status.to_string();
    let range = format!("{}XX", code.chars().next().unwrap());
    let response = if responses[&code].is_object() {
        &responses[&code]
    } else {
        &responses[&range]
    };
    let schema = &response["content"][content_type]["schema"];
    assert!(
        schema.is_object(),
        "{method} {path} {status} {content_type}: no schema in {responses}"
    );
    // The schema with the document's components beside it, so `#/components/...` resolves.
    let root = serde_json::json!({"allOf": [schema], "components": doc["components"]});
    let validator = jsonschema::draft202012::new(&root)
        .unwrap_or_else(|e| panic!("{method} {path}: not a schema: {e}"));
    let errors: Vec<String> = validator.iter_errors(body).map(|e| e.to_string()).collect();
    assert!(
        errors.is_empty(),
        "{method} {path} {status}: the response does not fit its schema: {errors:?}\n{body}"
    );
}

/// A labeler's browser, minus the browser: session cookie and CSRF token. Every JSON answer
/// it gets is checked against the server's OpenAPI document.
pub struct Labeler {
    pub client: reqwest::Client,
    pub base: String,
    pub cookie: String,
    pub csrf: String,
    /// The server's OpenAPI document.
    pub doc: Value,
}

impl Labeler {
    pub async fn join(base: &str, invite_path: &str) -> Labeler {
        let c = client();
        let r = c.get(format!("{base}{invite_path}")).send().await.unwrap();
        assert_eq!(r.status().as_u16(), 303, "join redirects to /label");
        let set = r.headers()["set-cookie"].to_str().unwrap().to_string();
        assert!(
            set.contains("HttpOnly") && set.contains("SameSite=Strict"),
            "{set}"
        );
        let cookie = set.split(';').next().unwrap().to_string();
        let page = c
            .get(format!("{base}/label"))
            .header("cookie", &cookie)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        let csrf = page
            .split("name=\"csrf-token\" content=\"")
            .nth(1)
            .and_then(|s| s.split('"').next())
            .expect("csrf meta")
            .to_string();
        let doc = c
            .get(format!("{base}/api/v1/openapi.json"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        Labeler {
            client: c,
            base: base.to_string(),
            cookie,
            csrf,
            doc,
        }
    }

    /// POSTs `body` to `path` with the session; a JSON answer must fit the document's schema.
    pub async fn post(&self, path: &str, body: Value) -> (u16, Value) {
        let r = self
            .client
            .post(format!("{}{path}", self.base))
            .header("cookie", &self.cookie)
            .header("x-csrf-token", &self.csrf)
            .json(&body)
            .send()
            .await
            .unwrap();
        let is_json = r
            .headers()
            .get("content-type")
            .is_some_and(|v| v.as_bytes() == b"application/json");
        let (status, v) = json(r).await;
        if is_json {
            validates(&self.doc, "post", path, status, "application/json", &v);
        }
        (status, v)
    }

    pub async fn queue(&self) -> Vec<Value> {
        let (s, v) = self.post("/label/queue", serde_json::json!({})).await;
        assert_eq!(s, 200, "{v}");
        v["assignments"].as_array().unwrap().clone()
    }

    pub async fn answer(&self, id: &str, choice: &str) -> (u16, Value) {
        self.post(
            "/label/answer",
            serde_json::json!({"assignment": id, "choice": choice, "key": "1", "decision_ms": 1234}),
        )
        .await
    }
}

/// The export as parsed JSON lines.
pub async fn export(base: &str, query: &str) -> Vec<Value> {
    let r = client()
        .get(format!("{base}/api/v1/export?{query}"))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let text = r.text().await.unwrap();
    text.lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The number of frames in a video, counted by ffprobe.
pub fn video_frames(video: &Path) -> usize {
    let o = Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-select_streams", "v:0"])
        .args(["-show_entries", "stream=nb_read_frames", "-of", "csv=p=0"])
        .arg(video)
        .output()
        .expect("ffprobe (make setup installs ffmpeg)");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).trim().parse().unwrap()
}

/// The pids of `pairlab worker --data DATA ... --job ID` processes (job ids repeat across the
/// servers of tests running at once; the data dir does not).
pub fn job_processes(data: &Path, id: i64) -> Vec<i32> {
    let data = data.to_string_lossy();
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmd
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if args.iter().any(|a| a == "worker")
            && args.windows(2).any(|w| w[0] == "--data" && w[1] == data)
            && args
                .windows(2)
                .any(|w| w[0] == "--job" && w[1] == id.to_string())
        {
            pids.push(pid);
        }
    }
    pids
}
