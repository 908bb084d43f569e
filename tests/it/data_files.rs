//! The data files users take away and bring back: the Parquet export read by pyarrow, pandas
//! and `datasets` as they are (and by the CLI, byte for byte the same), and a data dir from
//! before the Parquet store read as it is, then migrated without changing what it exports.

use std::path::Path;
use std::process::Command;

use crate::common::*;

async fn get_bytes(base: &str, path: &str) -> (u16, Vec<u8>) {
    let r = client()
        .get(format!("{base}{path}"))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    (r.status().as_u16(), r.bytes().await.unwrap().to_vec())
}

fn python() -> std::path::PathBuf {
    let py = Path::new(env!("CARGO_MANIFEST_DIR")).join(".deps/venv/bin/python");
    assert!(py.exists(), "{} is missing: run `make setup`", py.display());
    py
}

/// What a user runs on the two Parquet files and the JSON-lines export of the same labels:
/// pandas joins preference rows to trajectories by id, every array matches the JSON export
/// exactly and has Gymnasium's dtype, and `datasets` and pyarrow load both files.
const READ_EXPORT: &str = r#"
import json, sys, os, numpy as np, pandas as pd, pyarrow.parquet as pq, datasets
prefs_path, trajs_path, jsonl = sys.argv[1:4]
prefs = pd.read_parquet(prefs_path)
trajs = pd.read_parquet(trajs_path).set_index("id")
records = {r["pair_id"]: r for r in map(json.loads, open(jsonl))}
assert len(prefs) == len(records), (len(prefs), len(records))
assert trajs.index.is_unique
checked = 0
for row in prefs.itertuples():
    rec = records[str(row.pair_id)]
    for side in ("chosen", "rejected"):
        t = trajs.loc[getattr(row, side)]
        ref = rec[side]["trajectory"]
        obs = np.stack(t.observations)
        acts = np.stack(t.actions)
        assert obs.dtype == np.float64 and acts.dtype == np.float32, (obs.dtype, acts.dtype)
        assert np.array_equal(obs, np.array(ref["observations"])), side
        assert np.array_equal(acts, np.array(ref["actions"], dtype=np.float32)), side
        assert np.array_equal(np.stack(t.qpos), np.array(ref["qpos"])), side
        assert list(t.rewards) == ref["rewards"], side
        assert list(t.reward_terms["reward_dist"]) == ref["reward_terms"]["reward_dist"]
        assert t.seed == ref["seed"] and t.env_id == ref["env_id"]
        checked += 1
    assert sum(trajs.loc[row.chosen].rewards) >= sum(trajs.loc[row.rejected].rewards)
assert pq.read_schema(trajs_path).metadata[b"pairlab.format"] == b"pairlab-trajectories"
os.environ["HF_DATASETS_OFFLINE"] = "1"
cache = sys.argv[4]
p = datasets.load_dataset("parquet", data_files={"train": prefs_path}, split="train", cache_dir=cache)
t = datasets.load_dataset("parquet", data_files={"train": trajs_path}, split="train", cache_dir=cache)
assert p.num_rows == len(prefs) and t.num_rows == len(trajs)
assert {"chosen", "rejected", "tie", "labeled_at"} <= set(p.column_names), p.column_names
t0 = t.with_format("numpy")[0]
assert t0["observations"].shape == (101, 23), t0["observations"].shape
print(json.dumps({"preferences": len(prefs), "trajectories": len(trajs), "sides_checked": checked}))
"#;

#[tokio::test(flavor = "multi_thread")]
async fn the_parquet_export_loads_in_pandas_pyarrow_and_datasets_as_is() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let server = start(&data, &[]);
    let base = &server.base;
    let (s, prefs) = get_bytes(base, "/api/v1/export?format=parquet&source=synthetic").await;
    assert_eq!(s, 200);
    assert!(prefs.starts_with(b"PAR1"));
    let (s, trajs) = get_bytes(base, "/api/v1/export/trajectories?source=synthetic").await;
    assert_eq!(s, 200);
    let (s, jsonl) = get_bytes(base, "/api/v1/export?format=pairlab&source=synthetic").await;
    assert_eq!(s, 200);
    let p = |n: &str| dir.path().join(n);
    std::fs::write(p("prefs.parquet"), &prefs).unwrap();
    std::fs::write(p("trajs.parquet"), &trajs).unwrap();
    std::fs::write(p("prefs.jsonl"), &jsonl).unwrap();
    let o = Command::new(python())
        .args(["-c", READ_EXPORT])
        .args([
            p("prefs.parquet"),
            p("trajs.parquet"),
            p("prefs.jsonl"),
            p("hf-cache"),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        v,
        serde_json::json!({"preferences": PAIRS, "trajectories": 2 * PAIRS, "sides_checked": 2 * PAIRS})
    );

    // The CLI writes the same bytes.
    let out = ok(pairlab(&[
        "export",
        "--data",
        data.to_str().unwrap(),
        "--source",
        "synthetic",
        "--out",
        p("cli.parquet").to_str().unwrap(),
        "--trajectories",
        p("cli-trajs.parquet").to_str().unwrap(),
    ]));
    assert!(
        out.contains(&format!("\"trajectories\":{}", 2 * PAIRS)),
        "{out}"
    );
    assert_eq!(std::fs::read(p("cli.parquet")).unwrap(), prefs);
    assert_eq!(std::fs::read(p("cli-trajs.parquet")).unwrap(), trajs);

    // A Parquet trajectory file uploads like a JSON-lines one; half of one is refused.
    let upload = |body: Vec<u8>| {
        let base = base.clone();
        async move {
            let r = client()
                .post(format!("{base}/api/v1/uploads/trajectories?name=t.parquet"))
                .bearer_auth(ADMIN)
                .body(body)
                .send()
                .await
                .unwrap();
            (r.status().as_u16(), r.text().await.unwrap())
        }
    };
    let (s, body) = upload(trajs.clone()).await;
    assert_eq!(s, 201, "{body}");
    assert!(
        body.contains(&format!("\"trajectories\":{}", 2 * PAIRS)),
        "{body}"
    );
    let (s, body) = upload(trajs[..trajs.len() / 2].to_vec()).await;
    assert_eq!(s, 422, "{body}");
    assert!(body.contains("not a readable Parquet file"), "{body}");

    // Nothing selected: a clear refusal, not an empty file.
    let (s, body) = get_bytes(base, "/api/v1/export/trajectories?source=human").await;
    assert_eq!(s, 400, "{}", String::from_utf8_lossy(&body));
    assert!(String::from_utf8_lossy(&body).contains("no labels selected"));
    let (s, _) = get_bytes(base, "/api/v1/export/trajectories?format=parquet").await;
    assert_eq!(s, 400, "unknown parameters are refused");
    assert!(
        std::fs::read_dir(data.join("tmp"))
            .unwrap()
            .next()
            .is_none(),
        "no temporary file left in the data dir"
    );
}

/// Turns the project's Parquet trajectory objects back into the JSON objects pairlab stored
/// before (the JSON line of the trajectory, addressed by its SHA-256), repointing the catalog
/// the way that pairlab wrote it: a data dir from before the Parquet store.
fn make_old_data_dir(data: &Path) {
    let script = r#"
import hashlib, os, sqlite3, subprocess, sys
data, pairlab = sys.argv[1:3]
db = sqlite3.connect(os.path.join(data, "pairlab.sqlite"))
for (obj,) in db.execute("SELECT DISTINCT object FROM trajectories").fetchall():
    src = os.path.join(data, "objects", obj[:2], obj + ".parquet")
    out = os.path.join(data, "tmp", "one.jsonl")
    subprocess.run([pairlab, "convert", src, out], check=True, capture_output=True)
    line = open(out, "rb").read().rstrip(b"\n")
    new = hashlib.sha256(line).hexdigest()
    os.makedirs(os.path.join(data, "objects", new[:2]), exist_ok=True)
    open(os.path.join(data, "objects", new[:2], new + ".json"), "wb").write(line)
    os.remove(src)
    os.remove(out)
    db.execute("UPDATE trajectories SET object = ? WHERE object = ?", (new, obj))
db.commit()
"#;
    let o = Command::new(python())
        .args(["-c", script])
        .arg(data)
        .arg(env!("CARGO_BIN_EXE_pairlab"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn objects_of(data: &Path, ext: &str) -> usize {
    let mut n = 0;
    for d in std::fs::read_dir(data.join("objects")).unwrap() {
        for f in std::fs::read_dir(d.unwrap().path()).unwrap() {
            n += f.unwrap().path().extension().is_some_and(|e| e == ext) as usize;
        }
    }
    n
}

#[tokio::test(flavor = "multi_thread")]
async fn an_old_json_data_dir_is_read_as_it_is_and_migrates_to_parquet_exporting_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let export_now = |data: &Path| {
        let server = start(data, &[]);
        let base = server.base.clone();
        async move {
            let (s, b) = get_bytes(&base, "/api/v1/export?format=pairlab&source=synthetic").await;
            assert_eq!(s, 200);
            drop(server);
            b
        }
    };
    let before = export_now(&data).await;
    make_old_data_dir(&data);
    assert_eq!(objects_of(&data, "parquet"), 0);
    assert_eq!(objects_of(&data, "json"), 2 * PAIRS);
    // The server reads the old objects as they are.
    assert_eq!(export_now(&data).await, before);

    let out = ok(pairlab(&["migrate", "--data", data.to_str().unwrap()]));
    let m: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(m["converted"], 2 * PAIRS, "{m}");
    assert_eq!(m["rows"], 2 * PAIRS, "{m}");
    assert!(
        m["parquet_bytes"].as_u64().unwrap() * 2 < m["json_bytes"].as_u64().unwrap(),
        "{m}"
    );
    assert_eq!(objects_of(&data, "json"), 0);
    assert_eq!(objects_of(&data, "parquet"), 2 * PAIRS);
    assert_eq!(
        export_now(&data).await,
        before,
        "the same dataset after migrating"
    );
    // Again: nothing left to do.
    let out = ok(pairlab(&["migrate", "--data", data.to_str().unwrap()]));
    let m: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(
        (m["converted"].as_u64(), m["already"].as_u64()),
        (Some(0), Some(2 * PAIRS as u64))
    );
}

/// What a Minari user runs on the export: `minari.load_dataset` finds it, the env it names is
/// Gymnasium's and resets to each episode's first observation from its seed, and every array
/// equals the trajectory the Parquet export holds under the episode's `pairlab_id`. Prints
/// the ids in episode order.
const READ_MINARI: &str = r#"
import json, sys, numpy as np, pandas as pd, minari
dataset_id, trajs_path, prefs_path = sys.argv[1:4]
ds = minari.load_dataset(dataset_id)
trajs = pd.read_parquet(trajs_path).set_index("id")
prefs = pd.read_parquet(prefs_path)
assert ds.total_episodes == len(trajs), (ds.total_episodes, len(trajs))
assert ds.spec.env_spec.id == "Pusher-v5", ds.spec.env_spec
env = ds.recover_environment()
meta = list(ds.storage.get_episode_metadata(ds.episode_indices))
ids = []
for ep, m in zip(ds.iterate_episodes(), meta):
    t = trajs.loc[m["pairlab_id"]]
    ids.append(m["pairlab_id"])
    assert ep.observations.dtype == np.float64 and ep.actions.dtype == np.float32
    assert np.array_equal(ep.observations, np.stack(t.observations))
    assert np.array_equal(ep.actions, np.stack(t.actions))
    assert np.array_equal(ep.rewards, np.array(t.rewards))
    assert np.array_equal(ep.infos["qpos"], np.stack(t.qpos))
    assert np.array_equal(ep.infos["reward_dist"][1:], np.array(t.reward_terms["reward_dist"]))
    assert bool(ep.truncations[-1]) == bool(t.truncated) and not ep.truncations[:-1].any()
    assert m["seed"] == t.seed and m["total_steps"] == len(t.actions)
    obs0, _ = env.reset(seed=int(m["seed"]))
    assert np.array_equal(obs0, ep.observations[0]), "Gymnasium's reset gives the first observation"
assert set(prefs.chosen) | set(prefs.rejected) == set(ids)
print(json.dumps(ids))
"#;

#[test]
fn the_minari_export_loads_in_minari_and_imports_back_to_the_same_trajectories() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let p = |n: &str| dir.path().join(n);
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let export = |extra: &[&str]| {
        let mut args = vec![
            "export",
            "--data",
            data.to_str().unwrap(),
            "--source",
            "synthetic",
        ];
        args.extend_from_slice(extra);
        pairlab(&args)
    };
    let root = p("minari");
    let id = "pairlab/pusher/labeled-v0";
    let out = ok(export(&[
        "--format",
        "minari",
        "--out",
        &s(&root),
        "--dataset-id",
        id,
    ]));
    assert!(
        out.contains(&format!("\"episodes\":{}", 2 * PAIRS)),
        "{out}"
    );
    ok(export(&[
        "--out",
        &s(&p("prefs.parquet")),
        "--trajectories",
        &s(&p("trajs.parquet")),
    ]));
    let o = Command::new(python())
        .env("MINARI_DATASETS_PATH", &root)
        .args(["-c", READ_MINARI, id])
        .args([p("trajs.parquet"), p("prefs.parquet")])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ids: Vec<String> = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(ids.len(), 2 * PAIRS);

    // `pairlab import minari` reads it back: the same trajectories, bit for bit, but for what
    // Minari does not keep (who made them).
    ok(pairlab(&[
        "import",
        "minari",
        &s(&root.join(id)),
        "--out",
        &s(&p("back.parquet")),
    ]));
    let back = pairlab::data::trajectory::read_file(&p("back.parquet")).unwrap();
    let objects = pairlab::data::objects::Objects::open(&data).unwrap();
    assert_eq!(back.len(), ids.len());
    for (b, id) in back.iter().zip(&ids) {
        let mut t = objects.read_trajectory(id).unwrap();
        assert_eq!(b.policy, format!("minari:{}", "pairlab/pusher/labeled-v0"));
        t.policy.clone_from(&b.policy);
        (t.policy_seed, t.temperature) = (None, None);
        (t.noise_window, t.noise_cost) = (None, None);
        assert_eq!(*b, t, "{id}");
    }

    // The same id again is refused (Minari ids are versioned), as is a malformed id; nothing
    // half-written is left in the folder.
    let err = String::from_utf8(
        export(&["--format", "minari", "--out", &s(&root), "--dataset-id", id]).stderr,
    )
    .unwrap();
    assert!(err.contains("exists already"), "{err}");
    let err = String::from_utf8(
        export(&[
            "--format",
            "minari",
            "--out",
            &s(&root),
            "--dataset-id",
            "labeled",
        ])
        .stderr,
    )
    .unwrap();
    assert!(err.contains("Minari ids are `name-vN`"), "{err}");
    let left: Vec<_> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(left, ["pairlab"], "only the dataset's namespace: {left:?}");
}
