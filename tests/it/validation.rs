//! Issue 31, item 6: one validation at every entry. Trajectories with numbers the code cannot
//! use (observations beyond f32, rewards whose return is infinite) or an env nobody knows are
//! refused by the upload, `pairs add`, a job and the Minari import, naming the problem and
//! keeping nothing; `train bc` refuses what would make NaN weights; an answer's `key` is
//! printable text; and one header timeout holds for every connection (cleartext HTTP/2 is off).

use std::path::{Path, PathBuf};

use crate::common::*;
use hdf5_metno as hdf5;
use serde_json::{Value, json};

/// The template's rollout file with `edit` applied to each trajectory (index, record).
fn edited(edit: impl Fn(usize, &mut Value)) -> String {
    let text = std::fs::read_to_string(template_rollouts()).unwrap();
    let mut out = String::new();
    for (i, line) in text.lines().filter(|l| !l.trim().is_empty()).enumerate() {
        let mut t: Value = serde_json::from_str(line).unwrap();
        edit(i, &mut t);
        out.push_str(&t.to_string());
        out.push('\n');
    }
    out
}

/// The ways a trajectory can be unusable, each with what its refusal must say.
fn unusable() -> Vec<(&'static str, String, &'static str)> {
    vec![
        (
            "obs-1e39",
            edited(|i, t| {
                if i == 3 {
                    t["observations"][2][5] = json!(1e39);
                }
            }),
            "observations[2][5] is 1e39, beyond float32's range",
        ),
        (
            "obs-1e300",
            edited(|i, t| {
                if i == 0 {
                    t["observations"][0][0] = json!(1e300);
                }
            }),
            "observations[0][0] is 1e300, beyond float32's range",
        ),
        (
            "reward-overflow",
            edited(|i, t| {
                if i == 1 {
                    t["rewards"][0] = json!(1.7e308);
                    t["rewards"][1] = json!(1.7e308);
                }
            }),
            "rewards sum to inf: a return must be a finite number",
        ),
        (
            "unknown-env",
            // A name no built-in env, Gymnasium model or registered model has.
            edited(|_, t| t["env_id"] = json!("Pusher-v77")),
            "no env or model named \"Pusher-v77\"",
        ),
    ]
}

/// Files under `dir`, recursively.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            if e.file_type().unwrap().is_dir() {
                out.extend(files_under(&e.path()));
            } else {
                out.push(e.path());
            }
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread")]
async fn uploads_refuse_unusable_trajectories_and_keep_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let b = &server.base;
    let c = client();
    for (name, body, want) in unusable() {
        let r = c
            .post(format!("{b}/api/v1/uploads/trajectories?name={name}.jsonl"))
            .bearer_auth(ADMIN)
            .body(body)
            .send()
            .await
            .unwrap();
        let (s, v) = json(r).await;
        assert_eq!(
            (s, v["error"]["code"].as_str()),
            (422, Some("bad_upload")),
            "{name}: {v}"
        );
        let msg = v["error"]["message"].as_str().unwrap();
        assert!(msg.contains(want), "{name}: {msg}");
        assert!(
            msg.contains(&format!("{name}.jsonl")) && !msg.contains(".upload-"),
            "names the upload, not its temporary file: {msg}"
        );
    }
    let left = files_under(&server.data.join("uploads"));
    assert!(left.is_empty(), "refused uploads left {left:?}");
    let (_, arts) = api_get(b, "/api/v1/artifacts").await;
    assert_eq!(arts, json!([]), "no artifact from a refusal");
    // The file as it was is taken.
    let r = c
        .post(format!("{b}/api/v1/uploads/trajectories?name=good.jsonl"))
        .bearer_auth(ADMIN)
        .body(edited(|_, _| {}))
        .send()
        .await
        .unwrap();
    let (s, v) = json(r).await;
    assert_eq!((s, &v["trajectories"]), (201, &json!(2 * PAIRS)), "{v}");
}

#[test]
fn pairs_add_refuses_unusable_trajectories_and_adds_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let before = files_under(&data.join("objects")).len();
    for (name, body, want) in unusable() {
        let file = dir.path().join(format!("{name}.jsonl"));
        std::fs::write(&file, body).unwrap();
        let o = pairlab(&[
            "pairs",
            "add",
            "--data",
            data.to_str().unwrap(),
            "--trajectories",
            file.to_str().unwrap(),
        ]);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{name}: accepted");
        assert!(stderr.contains(want), "{name}: {stderr}");
    }
    assert_eq!(
        files_under(&data.join("objects")).len(),
        before,
        "nothing stored"
    );
}

/// A train_bc job given observations of 1e39 (written on the server, not uploaded) fails naming
/// the value; it used to "succeed" with NaN weights.
#[tokio::test(flavor = "multi_thread")]
async fn a_job_refuses_data_beyond_f32() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let b = &server.base;
    let (_, body, want) = unusable().remove(0);
    let data = dir.path().join("demos.jsonl");
    std::fs::write(&data, body).unwrap();
    let (s, v) = api_post(
        b,
        "/api/v1/jobs",
        json!({"kind": "train_bc", "params": {"data": data, "epochs": 1, "hidden": [8]}}),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    let id = v["id"].as_i64().unwrap();
    let job = wait_job(b, id, 120).await;
    assert_eq!(job["job"]["state"], "failed", "{job}");
    let err = job["job"]["error"].as_str().unwrap_or_default();
    assert!(err.contains(want), "{job}");
    let (_, arts) = api_get(b, "/api/v1/artifacts").await;
    assert_eq!(arts, json!([]), "no checkpoint recorded");
}

/// `train bc` on actions that are finite as f32 but whose squared error is not: refused before
/// anything is written (it used to write NaN weights).
#[test]
fn train_bc_refuses_non_finite_losses_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demos.jsonl");
    std::fs::write(
        &data,
        edited(|i, t| {
            let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
            for a in t["actions"].as_array_mut().unwrap() {
                for x in a.as_array_mut().unwrap() {
                    *x = json!(sign * 3e38);
                }
            }
        }),
    )
    .unwrap();
    let out = dir.path().join("bc");
    let o = pairlab(&[
        "train",
        "bc",
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--epochs",
        "2",
        "--hidden",
        "8",
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "trained: {stderr}");
    assert!(
        stderr.contains("the demonstrations give a non-finite training loss"),
        "{stderr}"
    );
    assert!(!out.exists(), "a checkpoint was written");
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// `group/name` (f64) of a Minari file, changed by `edit`.
fn edit_f64(file: &hdf5::File, path: &str, edit: impl FnOnce(&mut [f64])) {
    let (group, name) = path.rsplit_once('/').unwrap();
    let ds = file.dataset(path).unwrap();
    let shape = ds.shape();
    let mut v = ds.read_raw::<f64>().unwrap();
    drop(ds);
    edit(&mut v);
    let g = file.group(group).unwrap();
    g.unlink(name).unwrap();
    g.new_dataset::<f64>()
        .shape(shape)
        .create(name)
        .unwrap()
        .write_raw(&v)
        .unwrap();
}

/// A Minari dataset with stored states (so no replay compares its observations) holding an
/// observation of 1e39, or rewards whose return is infinite: the import refuses it, naming the
/// episode and the value, and writes nothing.
#[test]
fn minari_import_refuses_values_beyond_f32_and_infinite_returns() {
    let fixture =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/minari/pusher-states-v0");
    type Edit = fn(&mut [f64]);
    let cases: [(&str, Edit, &str); 2] = [
        (
            "episode_0/observations",
            |v| v[30] = 1e39,
            "observations[1][7] is 1e39, beyond float32's range",
        ),
        (
            "episode_1/rewards",
            |v| {
                v[0] = 1.7e308;
                v[1] = 1.7e308;
            },
            "rewards sum to inf",
        ),
    ];
    for (path, edit, want) in cases {
        let dir = tempfile::tempdir().unwrap();
        let ds = dir.path().join("ds");
        copy_dir(&fixture, &ds);
        {
            let f = hdf5::File::open_rw(ds.join("data/main_data.hdf5")).unwrap();
            edit_f64(&f, path, edit);
        }
        let out = dir.path().join("out.jsonl");
        let o = pairlab(&[
            "import",
            "minari",
            ds.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{path}: imported");
        let episode = path.split('/').next().unwrap();
        assert!(
            stderr.contains(want) && stderr.contains(episode),
            "{stderr}"
        );
        assert!(!out.exists(), "{path}: a file was written");
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "no temporary left"
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn an_answers_key_is_printable_text_only() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let b = &server.base;
    let ann = Labeler::join(b, &new_labeler(b, "ann").await).await;
    let q = ann.queue().await;
    let id = q[0]["id"].as_str().unwrap();
    for key in [
        "1\u{0}",
        "\u{202e}1",
        "\u{2066}1\u{2069}",
        "\u{7}",
        "1\n",
        "\u{200b}",
        "\u{feff}1",
        "\u{9b}1",
    ] {
        let (s, v) = ann
            .post(
                "/label/answer",
                json!({"assignment": id, "choice": "left", "key": key, "decision_ms": 900}),
            )
            .await;
        assert_eq!(s, 400, "{key:?} accepted: {v}");
        let msg = v["error"]["message"].as_str().unwrap();
        assert!(msg.contains("key must be printable text"), "{msg}");
        let c = key.chars().find(|c| !c.is_ascii_digit()).unwrap();
        assert!(msg.contains(&format!("U+{:04X}", c as u32)), "{msg}");
    }
    // Nothing was recorded: the pair is still open, and printable keys (a space, a letter, a
    // non-Latin one) are taken.
    for (key, at) in [(" ", 0), ("ж", 1)] {
        let id = q[at]["id"].as_str().unwrap();
        let (s, v) = ann
            .post(
                "/label/answer",
                json!({"assignment": id, "choice": "left", "key": key, "decision_ms": 900}),
            )
            .await;
        assert_eq!((s, &v["replayed"]), (200, &json!(false)), "{key:?}: {v}");
    }
    let (_, labels) = api_get(b, "/api/v1/labels").await;
    let mut keys: Vec<&str> = labels["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["key"].as_str().unwrap())
        .collect();
    keys.sort();
    assert_eq!(keys, [" ", "ж"]);
}

/// A cleartext HTTP/2 client (prior knowledge) is not served: its preface is answered as a
/// bad HTTP/1 request and the connection closed at once, so no connection outlives the header
/// timeout without a request (h2c kept such a connection 20 s, twice the documented 10 s).
#[test]
fn cleartext_http2_is_refused_at_once() {
    use std::io::{Read, Write};
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let addr = server.base.trim_start_matches("http://").to_string();
    let mut s = std::net::TcpStream::connect(&addr).unwrap();
    // The client preface and an empty SETTINGS frame; then nothing (no ping is answered).
    s.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00")
        .unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(15)))
        .unwrap();
    let t0 = std::time::Instant::now();
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => got.extend_from_slice(&buf[..n]),
        }
    }
    let took = t0.elapsed();
    assert!(
        got.is_empty() || got.starts_with(b"HTTP/1.1 "),
        "answered as HTTP/2: {:?}",
        &got[..got.len().min(16)]
    );
    assert!(took.as_secs() < 5, "the connection stayed open {took:?}");
    // HTTP/1.1 is served as before.
    let mut s = std::net::TcpStream::connect(&addr).unwrap();
    s.write_all(b"GET / HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
        .unwrap();
    let mut head = String::new();
    s.read_to_string(&mut head).unwrap();
    assert!(head.starts_with("HTTP/1.1 "), "{head}");
}
