//! A real consumer of the OpenAPI document: openapi-python-client generates a Python client
//! (httpx + attrs) from the document the real server serves, and that client calls the
//! server, typed: the API with a bearer token, the labeling calls with the session cookie. The
//! generator runs with `--fail-on-warning`, so a document it cannot read whole (an operation it
//! would skip, a schema it cannot parse) fails this test.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{Value, json};

use crate::common::*;

fn venv_bin(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(".deps/venv/bin")
        .join(name);
    assert!(p.exists(), "{} is missing: run `make setup`", p.display());
    p
}

/// What a user writes with the generated package: typed calls, typed answers. Prints what it
/// got, for the test to compare with plain requests.
const CALLS: &str = r#"
import json, sys
from pairlab_client import AuthenticatedClient, Client
from pairlab_client.api.api import create_token, get_stats, get_trajectory, list_pairs, list_tokens, export
from pairlab_client.api.jobs import create_job, get_job, list_jobs
from pairlab_client.api.label import queue
from pairlab_client.models import (
    Counts, CreatedToken, ErrorBody, JobDetail, JobRequest, JobRequestKind, JobRequestParams,
    JobRow, JobState, NewTokenBody, QueueAnswer, Role, Shown, Stats, TokenInfo,
)

base, admin_token, session_cookie, csrf = sys.argv[1:5]
admin = AuthenticatedClient(base_url=base, token=admin_token, raise_on_unexpected_status=True)
out = {}

stats = get_stats.sync(client=admin)
assert isinstance(stats, Stats) and isinstance(stats.counts, Counts), stats
assert isinstance(stats.counts.pairs, int) and isinstance(stats.at, int)
out["counts"] = stats.counts.to_dict()

pairs = list_pairs.sync(client=admin, limit=2)
assert all(isinstance(p.id, int) for p in pairs.items), pairs
out["pairs"] = {"ids": [p.id for p in pairs.items], "next_after": pairs.next_after}

made = create_token.sync(client=admin, body=NewTokenBody(name="from-python", role=Role.READER, expires_hours=1))
assert isinstance(made, CreatedToken), made
reader = AuthenticatedClient(base_url=base, token=made.token, raise_on_unexpected_status=True)
tokens = list_tokens.sync(client=admin)
assert all(isinstance(t, TokenInfo) and isinstance(t.role, Role) for t in tokens), tokens
out["tokens"] = [[t.name, t.role.value] for t in tokens]

# A refusal is typed too: the 4XX ErrorBody.
missing = get_trajectory.sync_detailed(client=reader, id=999999)
assert isinstance(missing.parsed, ErrorBody), missing
out["missing"] = [int(missing.status_code), missing.parsed.error.code]
nobody = get_stats.sync_detailed(client=Client(base_url=base))
assert isinstance(nobody.parsed, ErrorBody), nobody
out["unauthenticated"] = [int(nobody.status_code), nobody.parsed.error.code]
forbidden = create_job.sync_detailed(client=reader, body=JobRequest(kind=JobRequestKind.TRAIN_PPO))
out["reader_launches"] = [int(forbidden.status_code), forbidden.parsed.error.code]

job = create_job.sync(
    client=admin,
    body=JobRequest(kind=JobRequestKind.TRAIN_PPO, params=JobRequestParams.from_dict({"env": "CartPole-v1", "steps": 100})),
)
assert isinstance(job, JobRow) and isinstance(job.state, JobState), job
detail = get_job.sync(client=reader, id=job.id)
assert isinstance(detail, JobDetail) and detail.job.id == job.id, detail
out["job"] = {"id": job.id, "kind": job.kind, "state": detail.job.state.value, "steps": job.params["steps"]}
out["jobs"] = [j.id for j in list_jobs.sync(client=reader, limit=10)]

lines = export.sync(client=reader, source="synthetic")
assert isinstance(lines, str), type(lines)
out["export_lines"] = len(lines.splitlines())

# The labeling calls, with the session cookie as the credential.
labeler = AuthenticatedClient(base_url=base, token=session_cookie, prefix="", auth_header_name="Cookie", raise_on_unexpected_status=True)
held = queue.sync(client=labeler, x_csrf_token=csrf)
assert isinstance(held, QueueAnswer) and all(isinstance(a, Shown) for a in held.assignments), held
out["queue"] = {"ids": [a.id for a in held.assignments], "progress": held.progress.to_dict(), "video": held.assignments[0].left.video}
wrong = queue.sync_detailed(client=labeler, x_csrf_token="not-the-token")
out["wrong_csrf"] = [int(wrong.status_code), wrong.parsed.error.code]

print(json.dumps(out))
"#;

#[tokio::test(flavor = "multi_thread")]
async fn a_python_client_generated_from_the_document_calls_the_real_server() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    // No workers: the job the client launches stays queued.
    let server = start(&data, &["--workers", "0"]);
    let base = &server.base;

    // The document, as a consumer fetches it.
    let r = client()
        .get(format!("{base}/api/v1/openapi.json"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let doc_path = dir.path().join("openapi.json");
    std::fs::write(&doc_path, r.bytes().await.unwrap()).unwrap();

    // The command docs/api.md shows.
    let gen_dir = dir.path().join("gen");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/openapi-python-client.yaml");
    let o = Command::new(venv_bin("openapi-python-client"))
        .arg("generate")
        .arg("--path")
        .arg(&doc_path)
        .arg("--config")
        .arg(&config)
        .args(["--meta", "none", "--fail-on-warning", "--output-path"])
        .arg(gen_dir.join("pairlab_client"))
        .output()
        .unwrap();
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        o.status.success(),
        "the generator failed on the document:\n{said}"
    );
    assert!(
        !said.to_lowercase().contains("warning"),
        "the generator warned:\n{said}"
    );
    // Every operation became a function (none skipped).
    let doc: Value = serde_json::from_slice(&std::fs::read(&doc_path).unwrap()).unwrap();
    for (p, item) in doc["paths"].as_object().unwrap() {
        for (m, op) in item.as_object().unwrap() {
            let module = gen_dir.join(format!(
                "pairlab_client/api/{}/{}.py",
                op["tags"][0].as_str().unwrap(),
                op["operationId"].as_str().unwrap()
            ));
            assert!(module.exists(), "{m} {p}: no {}", module.display());
        }
    }

    // A labeler with a session, for the labeling calls.
    let invite = new_labeler(base, "ann").await;
    let ann = Labeler::join(base, &invite).await;

    // The counts as they stand before the client's calls (its queue call leases pairs).
    let (_, stats) = api_get(base, "/api/v1/stats").await;
    let o = Command::new(venv_bin("python"))
        .args(["-c", CALLS, base, ADMIN, &ann.cookie, &ann.csrf])
        .env("PYTHONPATH", &gen_dir)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "the generated client failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let got: Value = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!("{e}: {}", String::from_utf8_lossy(&o.stdout));
    });

    // What the typed client got is what plain requests get.
    assert_eq!(got["counts"], stats["counts"], "{got}");
    assert_eq!(got["counts"]["pairs"], json!(PAIRS));
    let (_, pairs) = api_get(base, "/api/v1/pairs?limit=2").await;
    let ids: Vec<&Value> = pairs["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| &p["id"])
        .collect();
    assert_eq!(got["pairs"]["ids"], json!(ids));
    assert_eq!(got["pairs"]["next_after"], pairs["next_after"]);
    let (_, tokens) = api_get(base, "/api/v1/tokens").await;
    let tokens: Vec<Value> = tokens
        .as_array()
        .unwrap()
        .iter()
        .map(|t| json!([t["name"], t["role"]]))
        .collect();
    assert_eq!(got["tokens"], json!(tokens));
    assert!(
        tokens.contains(&json!(["from-python", "reader"])),
        "{tokens:?}"
    );
    assert_eq!(got["missing"], json!([404, "not_found"]));
    assert_eq!(got["unauthenticated"], json!([401, "unauthorized"]));
    assert_eq!(got["reader_launches"], json!([403, "forbidden"]));
    let id = got["job"]["id"].as_i64().unwrap();
    let (_, job) = api_get(base, &format!("/api/v1/jobs/{id}")).await;
    assert_eq!(
        got["job"],
        json!({"id": id, "kind": job["job"]["kind"], "state": job["job"]["state"], "steps": 100})
    );
    assert_eq!(got["job"]["state"], "queued");
    let (_, jobs) = api_get(base, "/api/v1/jobs?limit=10").await;
    let job_ids: Vec<&Value> = jobs.as_array().unwrap().iter().map(|j| &j["id"]).collect();
    assert_eq!(got["jobs"], json!(job_ids));
    assert_eq!(
        got["export_lines"],
        json!(export(base, "source=synthetic").await.len())
    );
    // The queue holds what it held: the same assignments for a plain call.
    let held = ann.queue().await;
    let held: Vec<&Value> = held.iter().map(|a| &a["id"]).collect();
    assert_eq!(got["queue"]["ids"], json!(held));
    assert_eq!(
        got["queue"]["video"],
        json!(format!("/media/{}/left.mp4", held[0].as_str().unwrap()))
    );
    assert_eq!(got["wrong_csrf"], json!([403, "forbidden"]));
}
