//! The labeling server end to end: the real binary on an ephemeral port, a fresh SQLite file
//! and data dir per test, real rendered videos.

use crate::common::*;
use serde_json::{Value, json};

#[tokio::test(flavor = "multi_thread")]
async fn a_labelers_answers_land_on_the_sides_shown_and_export_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let base = &server.base;
    let ann = Labeler::join(base, &new_labeler(base, "ann").await).await;

    let q = ann.queue().await;
    assert_eq!(q.len(), 2, "the current pair and the next one");
    // The page learns opaque ids and media URLs, nothing else.
    for a in &q {
        let keys: Vec<&String> = a.as_object().unwrap().keys().collect();
        assert_eq!(keys, ["id", "lease_until", "left", "right"]);
        let id = a["id"].as_str().unwrap();
        assert_eq!(a["left"]["video"], format!("/media/{id}/left.mp4"));
    }
    // Queue again: the same two, no new leases.
    let again = ann.queue().await;
    assert_eq!(again, q);

    // Videos answer Range requests, so seeking works.
    let url = format!("{base}{}", q[0]["left"]["video"].as_str().unwrap());
    let r = ann
        .client
        .get(&url)
        .header("cookie", &ann.cookie)
        .header("range", "bytes=0-99")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 206);
    assert_eq!(r.headers()["content-type"], "video/mp4");
    assert!(
        r.headers()["content-range"]
            .to_str()
            .unwrap()
            .starts_with("bytes 0-99/")
    );
    assert_eq!(r.bytes().await.unwrap().len(), 100);
    // Without the session, nothing.
    let r = client().get(&url).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 401);

    let first = q[0]["id"].as_str().unwrap();
    let second = q[1]["id"].as_str().unwrap();
    let (s, v) = ann.answer(first, "left").await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["replayed"], false);
    assert_eq!(v["progress"]["done"], 1);
    // A retry of the same answer is acknowledged and not counted twice.
    let (s, v) = ann.answer(first, "left").await;
    assert_eq!((s, &v["replayed"]), (200, &json!(true)));
    // A different answer to an answered pair is refused.
    let (s, v) = ann.answer(first, "right").await;
    assert_eq!(s, 409, "{v}");
    assert_eq!(v["error"]["code"], "already_answered");
    let (s, _) = ann.answer(second, "right").await;
    assert_eq!(s, 200);

    let (_, labels) = api_get(base, "/api/v1/labels").await;
    let labels = labels["items"].as_array().unwrap();
    assert_eq!(labels.len(), 2);
    let exported = export(base, "format=pairlab").await;
    assert_eq!(exported.len(), 2);
    for (label, rec) in labels.iter().zip(&exported) {
        let (_, pair) = api_get(base, &format!("/api/v1/pairs/{}", label["pair_id"])).await;
        let left_traj = if label["left_is"] == "a" {
            &pair["traj_a"]
        } else {
            &pair["traj_b"]
        };
        let pressed_left = label["choice"] == "left";
        assert_eq!(
            &label["chosen_traj"] == left_traj,
            pressed_left,
            "{label} {pair}"
        );
        assert_eq!(
            rec["shown_left"],
            if pressed_left { "chosen" } else { "rejected" }
        );
        assert_eq!(rec["source"], "human");
        assert_eq!(rec["labeler"], "ann");
        assert_eq!(rec["provenance"]["decision_ms"], 1234);
        // The exported chosen trajectory is the one the label names.
        let (_, t) = api_get(
            base,
            &format!("/api/v1/trajectories/{}?arrays=true", label["chosen_traj"]),
        )
        .await;
        assert_eq!(rec["chosen"]["trajectory"], t["trajectory"]);
    }
    // `pairlab train dpo` reads the export as it is.
    let path = dir.path().join("prefs.jsonl");
    let text: String = exported.iter().map(|v| format!("{v}\n")).collect();
    std::fs::write(&path, text).unwrap();
    let pairs = pairlab::data::prefs::load_pairs(&path).unwrap();
    assert_eq!(pairs.len(), 2);

    // The other views: TRL chosen/rejected and soft labels.
    let trl = export(base, "format=trl").await;
    assert_eq!(trl.len(), 2);
    // The same float32 actions (this view writes them widened to float64 digits).
    let f32s = |v: &Value| -> Vec<Vec<f32>> { serde_json::from_value(v.clone()).unwrap() };
    assert_eq!(
        f32s(&trl[0]["chosen"]["actions"]),
        f32s(&exported[0]["chosen"]["trajectory"]["actions"])
    );
    assert_eq!(
        export(base, "format=chosen-rejected").await,
        trl,
        "trl is its old name"
    );
    let soft = export(base, "format=soft").await;
    assert!(
        soft.iter()
            .all(|r| r["preference"] == 1.0 || r["preference"] == 0.0)
    );
    // Synthetic labels of every pair; both = human + synthetic.
    assert_eq!(export(base, "source=synthetic").await.len(), PAIRS);
    assert_eq!(export(base, "source=both").await.len(), PAIRS + 2);
    assert_eq!(export(base, "labeler=nobody").await.len(), 0);
    assert_eq!(
        export(base, "labeler=ann&source=both").await.len(),
        2,
        "only ann's own labels"
    );
    assert_eq!(export(base, "labeler=ann&min_agreement=1").await.len(), 2);
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_requests_get_a_named_4xx_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let base = &server.base;
    let ann = Labeler::join(base, &new_labeler(base, "ann").await).await;
    let bob = Labeler::join(base, &new_labeler(base, "bob").await).await;
    let q = ann.queue().await;
    let id = q[0]["id"].as_str().unwrap();
    let c = client();
    let answer_url = format!("{base}/label/answer");
    let good = json!({"assignment": id, "choice": "left", "key": "1", "decision_ms": 10});

    // No CSRF token, a wrong one, no session.
    let r = c
        .post(&answer_url)
        .header("cookie", &ann.cookie)
        .json(&good)
        .send()
        .await
        .unwrap();
    let (s, v) = json(r).await;
    assert_eq!(
        (s, v["error"]["message"].as_str().unwrap()),
        (403, "missing X-CSRF-Token header")
    );
    let r = c
        .post(&answer_url)
        .header("cookie", &ann.cookie)
        .header("x-csrf-token", &bob.csrf)
        .json(&good)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    let r = c.post(&answer_url).json(&good).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 401);

    // Malformed bodies.
    let raw = |body: &'static str| {
        c.post(&answer_url)
            .header("cookie", &ann.cookie)
            .header("x-csrf-token", &ann.csrf)
            .header("content-type", "application/json")
            .body(body)
            .send()
    };
    let (s, v) = json(raw("{not json").await.unwrap()).await;
    assert_eq!((s, v["error"]["code"].as_str().unwrap()), (400, "bad_body"));
    let (s, v) = ann
        .post(
            "/label/answer",
            json!({"assignment": id, "choice": "maybe", "key": "1", "decision_ms": 1}),
        )
        .await;
    assert_eq!(s, 422);
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("unknown variant `maybe`"),
        "{v}"
    );
    let (s, v) = ann
        .post("/label/answer", json!({"assignment": id, "choice": "left"}))
        .await;
    assert_eq!(s, 422);
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("missing field `key`"),
        "{v}"
    );
    let (s, v) = ann
        .post(
            "/label/answer",
            json!({"assignment": id, "choice": "left", "key": "1", "decision_ms": -5}),
        )
        .await;
    assert_eq!(s, 400);
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("decision_ms"),
        "{v}"
    );
    let (s, v) = ann.answer("00000000000000000000000000000000", "left").await;
    assert_eq!(
        (s, v["error"]["code"].as_str().unwrap()),
        (404, "no_such_assignment")
    );
    let (s, v) = ann.answer("../../etc/passwd", "left").await;
    assert_eq!(s, 400, "{v}");
    // Someone else's assignment.
    let (s, v) = bob.answer(id, "left").await;
    assert_eq!(
        (s, v["error"]["code"].as_str().unwrap()),
        (403, "foreign_assignment")
    );
    // Too large a body: refused from its Content-Length, before it is sent.
    {
        use std::io::{Read, Write};
        let addr = base.trim_start_matches("http://");
        let mut tcp = std::net::TcpStream::connect(addr).unwrap();
        write!(
            tcp,
            "POST /label/answer HTTP/1.1\r\nHost: {addr}\r\nCookie: {}\r\nX-CSRF-Token: {}\r\n\
             Content-Type: application/json\r\nContent-Length: {}\r\n\r\n",
            ann.cookie,
            ann.csrf,
            2 << 20
        )
        .unwrap();
        let mut head = [0u8; 12];
        tcp.read_exact(&mut head).unwrap();
        assert_eq!(&head, b"HTTP/1.1 413");
    }
    // Someone else's media.
    let r = c
        .get(format!("{base}/media/{id}/left.mp4"))
        .header("cookie", &bob.cookie)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);

    // The API: no token, a reader doing an admin's job, bad parameters.
    let (s, _) = json(c.get(format!("{base}/api/v1/labels")).send().await.unwrap()).await;
    assert_eq!(s, 401);
    let (_, t) = api_post(
        base,
        "/api/v1/tokens",
        json!({"name": "r", "role": "reader"}),
    )
    .await;
    let reader = t["token"].as_str().unwrap();
    let r = c
        .post(format!("{base}/api/v1/labelers"))
        .bearer_auth(reader)
        .json(&json!({"name": "eve"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 403);
    let r = c
        .get(format!("{base}/api/v1/stats"))
        .bearer_auth(reader)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let (s, v) = api_get(base, "/api/v1/export?format=csv").await;
    assert_eq!(s, 400);
    assert!(v["error"]["message"].as_str().unwrap().contains("csv"));
    let (s, _) = api_get(base, "/api/v1/export?min_agreement=2").await;
    assert_eq!(s, 400);
    let (s, v) = api_get(base, "/api/v1/pairs?limit=abc").await;
    assert_eq!(s, 400, "{v}");
    let (s, _) = api_get(base, "/api/v1/trajectories/999999").await;
    assert_eq!(s, 404);
    let (s, v) = api_post(base, "/api/v1/labelers", json!({"name": "ann"})).await;
    assert_eq!(s, 400);
    assert!(
        v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("already exists")
    );

    // Nothing of that was written.
    let (_, stats) = api_get(base, "/api/v1/stats").await;
    assert_eq!(stats["counts"]["labels"], 0, "{stats}");
    assert_eq!(export(base, "").await.len(), 0);
}

#[tokio::test(flavor = "multi_thread")]
async fn every_pair_gets_k_labels_from_different_labelers_and_abandoned_leases_return() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &["--lease-secs", "2"]);
    let base = &server.base;
    let mut labelers = Vec::new();
    for name in ["ann", "bob", "cem"] {
        labelers.push(Labeler::join(base, &new_labeler(base, name).await).await);
    }
    // k = 2 for PAIRS pairs: ann and bob label everything; cem finds nothing left.
    let mut seen = Vec::new();
    for l in &labelers[..2] {
        let mut mine = std::collections::HashSet::new();
        loop {
            let q = l.queue().await;
            let Some(a) = q.first() else { break };
            let id = a["id"].as_str().unwrap().to_string();
            assert!(mine.insert(id.clone()));
            let (s, v) = l.answer(&id, "right").await;
            assert_eq!(s, 200, "{v}");
        }
        assert_eq!(mine.len(), PAIRS);
        seen.push(mine);
    }
    assert!(labelers[2].queue().await.is_empty());
    let (_, labels) = api_get(base, "/api/v1/labels").await;
    let labels = labels["items"].as_array().unwrap();
    assert_eq!(labels.len(), 2 * PAIRS);
    // The same labels, a page of 3 at a time.
    let (mut paged, mut after) = (Vec::new(), 0);
    loop {
        let (_, page) = api_get(base, &format!("/api/v1/labels?limit=3&after={after}")).await;
        let items = page["items"].as_array().unwrap();
        assert!(items.len() <= 3);
        paged.extend(items.iter().cloned());
        match page["next_after"].as_i64() {
            Some(n) => after = n,
            None => break,
        }
    }
    assert_eq!(&paged, labels);
    let (s, v) = api_get(base, "/api/v1/labels?limit=5000").await;
    assert_eq!(s, 400, "{v}");
    for who in ["ann", "bob"] {
        let mut pairs: Vec<i64> = labels
            .iter()
            .filter(|l| l["labeler"] == who)
            .map(|l| l["pair_id"].as_i64().unwrap())
            .collect();
        pairs.sort();
        pairs.dedup();
        assert_eq!(pairs.len(), PAIRS, "{who} never got a pair twice");
    }

    // A fresh project: dan leases and walks away; the lease runs out and eve gets the pairs.
    drop(server);
    let dir2 = tempfile::tempdir().unwrap();
    let server = start(&project(dir2.path()), &["--lease-secs", "1"]);
    let base = &server.base;
    let dan = Labeler::join(base, &new_labeler(base, "dan").await).await;
    let eve = Labeler::join(base, &new_labeler(base, "eve").await).await;
    let fay = Labeler::join(base, &new_labeler(base, "fay").await).await;
    let held = dan.queue().await;
    assert_eq!(held.len(), 2);
    // With k = 2, eve and fay take the other slots of dan's pairs and the rest.
    let e = eve.queue().await;
    let f = fay.queue().await;
    assert_eq!((e.len(), f.len()), (2, 2));
    tokio::time::sleep(std::time::Duration::from_millis(2500)).await;
    // dan's answer after the lease ran out is refused; the slot went back to the queue.
    let (s, v) = dan.answer(held[0]["id"].as_str().unwrap(), "left").await;
    assert_eq!(
        (s, v["error"]["code"].as_str().unwrap()),
        (410, "lease_expired"),
        "{v}"
    );
    // Every lease ran out unanswered: once the writer sweeps, only eve's fresh leases hold
    // slots.
    let _ = eve.queue().await;
    let (_, pairs2) = api_get(base, "/api/v1/pairs").await;
    let taken2: i64 = pairs2["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["taken"].as_i64().unwrap())
        .sum();
    assert_eq!(taken2, 2, "only eve's fresh leases hold slots");
}

#[tokio::test(flavor = "multi_thread")]
async fn undo_takes_back_the_last_answer_within_the_window() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &["--undo-secs", "1"]);
    let base = &server.base;
    let ann = Labeler::join(base, &new_labeler(base, "ann").await).await;
    let (s, v) = ann.post("/label/undo", json!({})).await;
    assert_eq!(
        (s, v["error"]["code"].as_str().unwrap()),
        (409, "nothing_to_undo")
    );
    let q = ann.queue().await;
    let id = q[0]["id"].as_str().unwrap();
    assert_eq!(ann.answer(id, "left").await.0, 200);
    let (s, v) = ann.post("/label/undo", json!({})).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["assignment"]["id"], id, "the undone pair comes back");
    assert_eq!(v["progress"]["done"], 0);
    assert_eq!(
        export(base, "").await.len(),
        0,
        "an undone label is not exported"
    );
    // The pair is answered again, differently this time.
    let (s, _) = ann.answer(id, "right").await;
    assert_eq!(s, 200);
    let ex = export(base, "").await;
    assert_eq!(ex.len(), 1);
    assert_eq!(ex[0]["shown_left"], "rejected");
    tokio::time::sleep(std::time::Duration::from_millis(1300)).await;
    let (s, _) = ann.post("/label/undo", json!({})).await;
    assert_eq!(s, 409, "past the window");
    let (_, stats) = api_get(base, "/api/v1/stats").await;
    assert_eq!(stats["counts"]["labels_undone"], 1);
}

#[tokio::test(flavor = "multi_thread")]
async fn acknowledged_labels_survive_kill_9() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let mut server = start(&data, &[]);
    let base = server.base.clone();
    let ann = Labeler::join(&base, &new_labeler(&base, "ann").await).await;
    let bob = Labeler::join(&base, &new_labeler(&base, "bob").await).await;
    // Concurrent submissions from two labelers (grouped into shared transactions).
    let mut acked = 0;
    for _ in 0..PAIRS {
        let (qa, qb) = tokio::join!(ann.queue(), bob.queue());
        let (ra, rb) = tokio::join!(
            ann.answer(qa[0]["id"].as_str().unwrap(), "left"),
            bob.answer(qb[0]["id"].as_str().unwrap(), "equal")
        );
        acked += (ra.0 == 200) as usize + (rb.0 == 200) as usize;
    }
    assert_eq!(acked, 2 * PAIRS);
    // SIGKILL: no shutdown, no checkpoint.
    server.child.kill().unwrap();
    server.child.wait().unwrap();
    drop(server);
    let server = start(&data, &[]);
    let ex = export(&server.base, "").await;
    assert_eq!(ex.len(), acked);
    assert_eq!(ex.iter().filter(|r| r["tie"] == true).count(), PAIRS);
    let (_, stats) = api_get(&server.base, "/api/v1/stats").await;
    let q = &stats["quality"];
    assert_eq!(q["overall"]["labels"], 2 * PAIRS);
    let ann_q = q["labelers"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["labeler"] == "ann")
        .unwrap();
    assert_eq!(ann_q["left_rate"], 1.0);
    assert_eq!(ann_q["median_decision_ms"], 1234.0);
    assert_eq!(q["fleiss_pairs"], PAIRS);
    assert_eq!(q["cohen_kappa"][0]["common_pairs"], PAIRS);
    assert!(ann_q["synthetic_agreement"]["n"].as_u64().unwrap() == PAIRS as u64);
}

#[tokio::test(flavor = "multi_thread")]
async fn the_real_server_serves_the_generated_openapi_document() {
    // What it describes is checked against the router in `router::`; here: the real binary
    // serves that document at the same URL, without a token.
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let r = client()
        .get(format!("{}/api/v1/openapi.json", server.base))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let doc: Value = r.json().await.unwrap();
    assert_eq!(
        doc,
        serde_json::to_value(pairlab::web::openapi::document()).unwrap()
    );
    assert!(doc["paths"]["/api/v1/jobs"]["post"]["requestBody"].is_object());
}
