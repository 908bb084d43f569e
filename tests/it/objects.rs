//! Objects in a real S3-compatible bucket (SeaweedFS, `tests/it/s3.rs`): the store itself
//! (content addressing, create-if-absent, reads checked against their id, credentials
//! enforced), and a whole project in a bucket through the real binary: `pairs add`, the
//! labeling server's media (Range, padding, no store headers), the export, and a job run by a
//! `pairlab worker` in a folder of its own, as on another host.

use std::path::{Path, PathBuf};
use std::process::Command;

use futures_util::StreamExt;
use object_store::{ObjectStore, ObjectStoreExt};
use pairlab::data::objects::{ObjectError, Objects, S3Settings};

use crate::common::*;
use crate::s3::{self, S3};

/// A prefix no other test (or earlier run) uses.
fn prefix(name: &str) -> String {
    format!("{name}-{}-{}", std::process::id(), pairlab::store::now_ms())
}

/// A raw client on the test bucket, to look at (or tamper with) what pairlab stored.
fn raw(s: &S3) -> object_store::aws::AmazonS3 {
    object_store::aws::AmazonS3Builder::new()
        .with_bucket_name(&s.bucket)
        .with_endpoint(&s.endpoint)
        .with_allow_http(true)
        .with_region("us-east-1")
        .with_access_key_id(&s.access_key_id)
        .with_secret_access_key(&s.secret_access_key)
        .build()
        .unwrap()
}

async fn keys(s: &S3, prefix: &str) -> Vec<String> {
    let c = raw(s);
    let p = object_store::path::Path::from(prefix);
    let mut l = c.list(Some(&p));
    let mut out = Vec::new();
    while let Some(m) = l.next().await {
        out.push(m.unwrap().location.to_string());
    }
    out.sort();
    out
}

/// Files under `dir` (recursively) whose name ends with `ext`.
fn files(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in rd {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(files(&p, ext));
        } else if p.to_string_lossy().ends_with(ext) {
            out.push(p);
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread")]
async fn a_bucket_stores_by_content_checks_what_it_reads_and_enforces_credentials() {
    let Some(s) = s3::server() else { return };
    let dir = tempfile::tempdir().unwrap();
    let p = prefix("store");
    let root = dir.path().join("data");
    let o = Objects::open_s3(&root, &s.bucket, &p, &s.settings()).unwrap();
    assert!(o.is_remote());
    assert_eq!(o.url().unwrap(), format!("s3://{}/{p}", s.bucket));

    let o2 = o.clone();
    let (a, again, bytes, exists, local) = tokio::task::spawn_blocking(move || {
        let a = o2.put(b"hello bucket", "json").unwrap();
        let again = o2.put(b"hello bucket", "json").unwrap();
        let bytes = o2.read(&a, "json").unwrap();
        let exists = o2.exists(&a, "json").unwrap();
        let local = o2.local(&a, "json").unwrap();
        (a, again, bytes, exists, local)
    })
    .await
    .unwrap();
    assert_eq!(a, again, "content addressed");
    assert_eq!(bytes, b"hello bucket");
    assert!(exists);
    assert_eq!(
        keys(s, &p).await,
        [format!("{p}/objects/{}/{a}.json", &a[..2])],
        "one object, under the prefix, in the data dir's layout"
    );
    // The local copy is a cache in the data dir, and nothing else lands there.
    assert!(local.starts_with(root.join("cache/objects")), "{local:?}");
    assert_eq!(std::fs::read(&local).unwrap(), b"hello bucket");
    assert!(!root.join("objects").exists());
    // From async code: the same path, fetched on a blocking thread.
    assert_eq!(o.fetch(&a, "json").await.unwrap(), local);

    // Names outside the store are refused before any request.
    assert!(matches!(
        o.path("../../etc/passwd", "json"),
        Err(ObjectError::BadId(_))
    ));
    // A missing object is an error naming the key.
    let missing = "0".repeat(64);
    let o2 = o.clone();
    let e = tokio::task::spawn_blocking(move || o2.read(&missing, "mp4"))
        .await
        .unwrap()
        .unwrap_err()
        .to_string();
    assert!(e.contains(&format!("{p}/objects/00/")), "{e}");
    assert!(!o.exists(&"0".repeat(64), "mp4").unwrap());

    // An object whose bytes do not match its name is refused, not used.
    let fake = "ab".repeat(32);
    raw(s)
        .put(
            &object_store::path::Path::from(format!("{p}/objects/ab/{fake}.png")),
            b"not the bytes this name promises".to_vec().into(),
        )
        .await
        .unwrap();
    let o2 = o.clone();
    let f = fake.clone();
    let e = tokio::task::spawn_blocking(move || o2.local(&f, "png"))
        .await
        .unwrap()
        .unwrap_err();
    assert!(matches!(e, ObjectError::Corrupt { .. }), "{e}");
    assert!(e.to_string().contains("refusing a corrupt object"), "{e}");
    assert!(!o.path(&fake, "png").unwrap().exists(), "nothing cached");

    // Wrong credentials and a missing bucket fail at open, with the store's answer.
    let wrong = S3Settings {
        secret_access_key: Some("not-the-secret".into()),
        ..s.settings()
    };
    let e = Objects::open_s3(&root, &s.bucket, &p, &wrong)
        .unwrap_err()
        .to_string();
    assert!(e.contains(&format!("s3://{}/{p}", s.bucket)), "{e}");
    let e = Objects::open_s3(&root, "no-such-bucket-here", "", &s.settings())
        .unwrap_err()
        .to_string();
    assert!(e.contains("s3://no-such-bucket-here"), "{e}");
}

#[test]
fn objects_urls_are_parsed_at_the_edge() {
    use pairlab::data::objects::ObjectsUrl;
    let ok = |u: &str| u.parse::<ObjectsUrl>().unwrap();
    assert_eq!(
        ok("s3://my-bucket/team/a/"),
        ObjectsUrl::S3 {
            bucket: "my-bucket".into(),
            prefix: "team/a".into()
        }
    );
    assert_eq!(ok("s3://my-bucket").to_string(), "s3://my-bucket");
    assert_eq!(
        ok("file:///srv/objects"),
        ObjectsUrl::Dir("/srv/objects".into())
    );
    assert_eq!(ok("/srv/objects"), ObjectsUrl::Dir("/srv/objects".into()));
    for (bad, says) in [
        ("s3://", "bucket name"),
        ("s3://UPPER/x", "bucket name"),
        ("s3://bucket/a/../b", "'..'"),
        ("gs://bucket", "unknown scheme"),
        ("file://", "no folder"),
    ] {
        let e = bad.parse::<ObjectsUrl>().unwrap_err().to_string();
        assert!(e.contains(says) && e.contains(bad), "{bad}: {e}");
    }
}

/// `pairlab` with the bucket's credentials in its environment.
fn pairlab_s3(s: &S3) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pairlab"));
    c.envs(s.env());
    c
}

#[tokio::test(flavor = "multi_thread")]
async fn a_project_in_a_bucket_is_labeled_exported_and_worked_on_from_another_folder() {
    let Some(s) = s3::server() else { return };
    let dir = tempfile::tempdir().unwrap();
    let p = prefix("project");
    let url = s.url(&p);
    let data = dir.path().join("server");

    // Pairs made into the bucket: the data dir keeps the database, no object file.
    let o = pairlab_s3(s)
        .args(["pairs", "add", "--data"])
        .arg(&data)
        .args(["--objects", &url, "--trajectories"])
        .arg(template_rollouts())
        .args([
            "--labels-per-pair",
            "2",
            "--gold-fraction",
            "0",
            "--repeat-fraction",
            "0",
        ])
        .output()
        .unwrap();
    ok(o);
    for ext in [".parquet", ".mp4", ".png", ".json"] {
        assert!(files(&data, ext).is_empty(), "{ext} files in {data:?}");
    }
    let stored = keys(s, &p).await;
    let count = |ext: &str| stored.iter().filter(|k| k.ends_with(ext)).count();
    assert_eq!(count(".parquet"), 2 * PAIRS, "{stored:?}");
    // (Posters of identical first frames are one object.)
    assert!(
        count(".mp4") >= 2 * PAIRS && count(".png") >= 1,
        "{stored:?}"
    );

    // The same rollouts stored on disk name the same trajectory objects (content addressing
    // is the same in both stores).
    let local = project(dir.path());
    let mut on_disk: Vec<String> = files(&local.join("objects"), ".parquet")
        .iter()
        .map(|f| f.file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    let mut in_bucket: Vec<String> = stored
        .iter()
        .filter(|k| k.ends_with(".parquet"))
        .map(|k| {
            k.rsplit('/')
                .next()
                .unwrap()
                .trim_end_matches(".parquet")
                .to_string()
        })
        .collect();
    on_disk.sort();
    in_bucket.sort();
    assert_eq!(on_disk, in_bucket);

    // The server on the bucket, running no jobs itself.
    let mut cmd = pairlab_s3(s);
    cmd.env("PAIRLAB_OBJECTS", &url);
    let server = start_command(cmd, &data, &["--workers", "0"]);
    let base = &server.base;
    let ann = Labeler::join(base, &new_labeler(base, "ann").await).await;
    let q = ann.queue().await;
    assert_eq!(q.len(), 2);
    let video = format!("{base}{}", q[0]["left"]["video"].as_str().unwrap());
    let get = |range: Option<&'static str>| {
        let mut r = ann.client.get(&video).header("cookie", &ann.cookie);
        if let Some(range) = range {
            r = r.header("range", range);
        }
        r.send()
    };
    let r = get(Some("bytes=0-99")).await.unwrap();
    assert_eq!(r.status().as_u16(), 206);
    assert!(
        r.headers()["content-range"]
            .to_str()
            .unwrap()
            .starts_with("bytes 0-99/")
    );
    assert_eq!(r.bytes().await.unwrap().len(), 100);
    let r = get(None).await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    for h in ["etag", "last-modified"] {
        assert!(
            r.headers().get(h).is_none(),
            "{h}: the store's headers would un-blind"
        );
    }
    assert_eq!(r.headers()["content-type"], "video/mp4");
    let body = r.bytes().await.unwrap();
    // The labeler's copy is padded: no stored video has exactly its length.
    let sizes: Vec<usize> = {
        let c = raw(s);
        let mut v = Vec::new();
        for k in stored.iter().filter(|k| k.ends_with(".mp4")) {
            let m = c
                .head(&object_store::path::Path::from(k.as_str()))
                .await
                .unwrap();
            v.push(m.size as usize);
        }
        v
    };
    assert!(!sizes.contains(&body.len()), "{} in {sizes:?}", body.len());
    assert!(body.len() > *sizes.iter().min().unwrap());

    for a in &q {
        let (st, v) = ann.answer(a["id"].as_str().unwrap(), "left").await;
        assert_eq!(st, 200, "{v}");
    }
    // The export reads the trajectories back out of the bucket.
    let (st, trajs) = {
        let r = client()
            .get(format!("{base}/api/v1/export/trajectories?source=human"))
            .bearer_auth(ADMIN)
            .send()
            .await
            .unwrap();
        (r.status().as_u16(), r.bytes().await.unwrap())
    };
    assert_eq!(st, 200);
    assert!(trajs.starts_with(b"PAR1"), "a Parquet file");
    assert_eq!(export(base, "source=human").await.len(), 2);

    // A worker in a folder of its own (as on another host; the SQLite file stands in for the
    // shared database) runs a job that reads every pair's trajectories from the bucket.
    let policy = untrained_pusher(dir.path());
    let id = crate::jobs::launch(
        base,
        "score_queue",
        serde_json::json!({"strategy": "uncertainty", "project": "default",
                           "policy": policy.to_str().unwrap()}),
    )
    .await;
    let elsewhere = dir.path().join("worker-host");
    let mut worker = pairlab_s3(s)
        .args(["worker", "--data"])
        .arg(&elsewhere)
        .args(["--database", data.join("pairlab.sqlite").to_str().unwrap()])
        .args(["--objects", &url])
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let v = wait_job(base, id, 180).await;
    let _ = worker.kill();
    let _ = worker.wait();
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    assert!(
        v["job"]["metrics"]["summary"]["pairs"].as_u64().unwrap() > 0,
        "{v}"
    );
    // The worker read verified copies into its own cache, and stored nothing of its own.
    let cached = files(&elsewhere.join("cache/objects"), ".parquet");
    assert!(!cached.is_empty(), "the worker's cache is empty");
    assert!(!elsewhere.join("objects").exists());
}

#[tokio::test(flavor = "multi_thread")]
async fn two_servers_on_one_database_serve_an_assignment_the_same_bytes() {
    // Two servers with data dirs of their own on one database and one object folder (as
    // replicas would be): a labeler's session and the media padding hold on both, so a Range
    // request may reach either.
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let objects = format!("file://{}", data.display());
    let database = data.join("pairlab.sqlite");
    let a = start(&data, &["--workers", "0"]);
    let other = dir.path().join("replica");
    let b = start(
        &other,
        &[
            "--workers",
            "0",
            "--database",
            database.to_str().unwrap(),
            "--objects",
            &objects,
        ],
    );
    assert!(
        !other.join("objects").exists(),
        "the replica stores no object of its own"
    );
    let ann = Labeler::join(&a.base, &new_labeler(&a.base, "ann").await).await;
    let q = ann.queue().await;
    let path = q[0]["left"]["video"].as_str().unwrap();
    let get = |base: &str, range: Option<&'static str>| {
        let mut r = ann
            .client
            .get(format!("{base}{path}"))
            .header("cookie", &ann.cookie);
        if let Some(range) = range {
            r = r.header("range", range);
        }
        r.send()
    };
    let from_a = get(&a.base, None).await.unwrap();
    assert_eq!(from_a.status().as_u16(), 200);
    let from_a = from_a.bytes().await.unwrap();
    let from_b = get(&b.base, None).await.unwrap();
    assert_eq!(
        from_b.status().as_u16(),
        200,
        "the session holds on the other server"
    );
    assert_eq!(
        from_b.bytes().await.unwrap(),
        from_a,
        "the same padded bytes"
    );
    // A seek answered by the other server continues the same file.
    let tail = get(&b.base, Some("bytes=100-")).await.unwrap();
    assert_eq!(tail.status().as_u16(), 206);
    assert_eq!(tail.bytes().await.unwrap(), from_a[100..]);
    // No key file is made any more: the key is the database's.
    assert!(!data.join("media.key").exists() && !other.join("media.key").exists());
}
