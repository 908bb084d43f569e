//! The server under hostile or careless use: slow and greedy clients, media that could tell
//! the sides apart, names and headers, access taken back, repeats kept apart from their
//! originals (the real `pairlab serve`).

use crate::common::*;
use serde_json::json;

/// A raw HTTP/1.1 request on a fresh connection; the response's status code (None: the
/// connection was refused, reset or closed without an answer).
fn raw_status(addr: &str, request: &str) -> Option<u16> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(std::time::Duration::from_secs(10)))
        .unwrap();
    s.write_all(request.as_bytes()).ok()?;
    let mut buf = [0u8; 64];
    let n = s.read(&mut buf).ok()?;
    let head = String::from_utf8_lossy(&buf[..n]);
    head.strip_prefix("HTTP/1.1 ")?.get(..3)?.parse().ok()
}

/// Whether the server closed `s` within `secs` (a read returns end-of-file or an error).
fn closed_within(s: &mut std::net::TcpStream, secs: u64) -> bool {
    use std::io::Read;
    s.set_read_timeout(Some(std::time::Duration::from_secs(secs)))
        .unwrap();
    let mut buf = [0u8; 4096];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => continue, // a response, then the close
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                return false;
            }
            Err(_) => return true,
        }
    }
}

#[test]
fn slow_and_greedy_clients_cannot_lock_labelers_out() {
    use std::io::Write;
    use std::time::{Duration, Instant};
    let dir = tempfile::tempdir().unwrap();
    let server = start(
        &project(dir.path()),
        &[
            "--header-timeout-secs",
            "2",
            "--request-timeout-secs",
            "3",
            "--max-connections",
            "40",
            "--max-in-flight-per-client",
            "2",
        ],
    );
    let addr = server.base.trim_start_matches("http://").to_string();
    let get = "GET / HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n";
    assert_eq!(raw_status(&addr, get), Some(200));

    // A slowloris: 60 connections (over the cap of 40), each sending a header line now and
    // then but never finishing its headers.
    let mut slow: Vec<std::net::TcpStream> = (0..60)
        .filter_map(|_| {
            let mut s = std::net::TcpStream::connect(&addr).ok()?;
            s.write_all(b"GET / HTTP/1.1\r\nhost: x\r\n").ok()?;
            Some(s)
        })
        .collect();
    assert_eq!(slow.len(), 60);
    let t0 = Instant::now();
    // Over the cap, a new client is told to come back (503), never left hanging; once the
    // slow clients' header time is up, it is served.
    let mut statuses = Vec::new();
    loop {
        for s in &mut slow {
            let _ = s.write_all(b"x-slow: 1\r\n");
        }
        let st = raw_status(&addr, get);
        statuses.push(st);
        if st == Some(200) {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "never served while the slowloris ran: {statuses:?}"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(
        statuses.iter().all(|s| matches!(s, Some(200) | Some(503))),
        "{statuses:?}"
    );
    // Every slow connection was closed by the server.
    for s in &mut slow {
        assert!(closed_within(s, 10), "a slow connection still open");
    }

    // An idle keep-alive connection is closed after the header timeout too.
    let mut idle = std::net::TcpStream::connect(&addr).unwrap();
    idle.write_all(b"GET / HTTP/1.1\r\nhost: x\r\n\r\n")
        .unwrap();
    assert!(
        closed_within(&mut idle, 10),
        "an idle keep-alive connection stays open"
    );

    // Two requests in flight from one client (uploads whose bodies never finish): its third
    // gets 429, the two get 408 when the request timeout is up, then it is served again.
    let post = format!(
        "POST /api/v1/uploads/trajectories?name=slow.jsonl HTTP/1.1\r\nhost: x\r\nauthorization: Bearer {ADMIN}\r\ncontent-length: 100000\r\n\r\n{{"
    );
    let mut hogs: Vec<std::net::TcpStream> = (0..2)
        .map(|_| {
            let mut s = std::net::TcpStream::connect(&addr).unwrap();
            s.write_all(post.as_bytes()).unwrap();
            s
        })
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    let as_admin = format!(
        "GET /api/v1/jobs HTTP/1.1\r\nhost: x\r\nauthorization: Bearer {ADMIN}\r\nconnection: close\r\n\r\n"
    );
    assert_eq!(raw_status(&addr, &as_admin), Some(429));
    // Another client at the same address (a labeler behind the same NAT) is not capped.
    assert_eq!(raw_status(&addr, get), Some(200));
    for s in &mut hogs {
        use std::io::Read;
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let mut buf = [0u8; 64];
        let n = s.read(&mut buf).unwrap();
        let head = String::from_utf8_lossy(&buf[..n]).to_string();
        assert!(head.starts_with("HTTP/1.1 408"), "{head}");
    }
    assert_eq!(raw_status(&addr, &as_admin), Some(200));
}

#[tokio::test(flavor = "multi_thread")]
async fn media_responses_do_not_tell_the_sides_or_the_repeats_apart() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let b = &server.base;
    // Every pair wants 2 labels: two labelers see the same videos, as a repeat would.
    let mut shown: Vec<(Vec<u8>, Vec<u8>)> = Vec::new(); // (video as served, without padding)
    for name in ["ann", "bob"] {
        let l = Labeler::join(b, &new_labeler(b, name).await).await;
        for _ in 0..PAIRS {
            let q = l.queue().await;
            let a = &q[0];
            for side in ["left", "right"] {
                for kind in ["video", "poster"] {
                    let url = format!("{b}{}", a[side][kind].as_str().unwrap());
                    let r = l
                        .client
                        .get(&url)
                        .header("cookie", &l.cookie)
                        .send()
                        .await
                        .unwrap();
                    assert_eq!(r.status().as_u16(), 200);
                    let mut names: Vec<String> =
                        r.headers().keys().map(|k| k.to_string()).collect();
                    names.sort();
                    // Nothing that names the file (no ETag, no Last-Modified): only the type,
                    // the length and headers every response has.
                    assert_eq!(
                        names,
                        [
                            "accept-ranges",
                            "cache-control",
                            "content-length",
                            "content-security-policy",
                            "content-type",
                            "date",
                            "referrer-policy",
                            "x-content-type-options",
                            "x-frame-options"
                        ],
                        "{url}"
                    );
                    let body = r.bytes().await.unwrap().to_vec();
                    if kind == "video" {
                        // Strip the trailing MP4 `free` box the server appended.
                        let mut i = 0;
                        let mut last = 0;
                        while i + 8 <= body.len() {
                            last = i;
                            let n = u32::from_be_bytes(body[i..i + 4].try_into().unwrap()) as usize;
                            assert!(n >= 8, "a box of {n} bytes at {i}");
                            i += n;
                        }
                        assert_eq!(i, body.len(), "the video is whole MP4 boxes");
                        assert_eq!(&body[last + 4..last + 8], b"free");
                        let original = body[..last].to_vec();
                        shown.push((body, original));
                    }
                }
            }
            let (s, _) = l.answer(a["id"].as_str().unwrap(), "left").await;
            assert_eq!(s, 200);
        }
    }
    // Each video was shown twice (once per labeler): the same picture, different bytes.
    assert_eq!(shown.len(), 2 * 2 * PAIRS);
    let mut by_original: std::collections::HashMap<&[u8], Vec<&[u8]>> = Default::default();
    for (served, original) in &shown {
        by_original.entry(original).or_default().push(served);
    }
    assert_eq!(
        by_original.len(),
        2 * PAIRS,
        "every trajectory's video twice"
    );
    let differ = by_original
        .values()
        .filter(|v| v.len() == 2 && v[0].len() != v[1].len())
        .count();
    assert!(
        differ >= 2 * PAIRS - 1,
        "a video shown again has another length ({differ} of {} did)",
        2 * PAIRS
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn names_are_printable_pages_carry_security_headers_and_cookies_can_be_secure() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    {
        let server = start(&data, &[]);
        let b = &server.base;
        for bad in [
            "evil\u{202E}gnp.exe",
            "nul\u{0}byte",
            "zero\u{200B}width",
            "  ",
        ] {
            let (s, v) = api_post(b, "/api/v1/labelers", json!({"name": bad})).await;
            assert_eq!(s, 400, "{bad:?}: {v}");
            assert!(
                v["error"]["message"]
                    .as_str()
                    .unwrap()
                    .contains("a labeler's name must be"),
                "{v}"
            );
            let (s, _) =
                api_post(b, "/api/v1/tokens", json!({"name": bad, "role": "reader"})).await;
            assert_eq!(s, 400, "{bad:?}");
        }
        let (_, labelers) = api_get(b, "/api/v1/labelers").await;
        assert_eq!(labelers.as_array().unwrap().len(), 0, "nothing written");
        for path in ["/", "/admin", "/static/label.js", "/api/v1/labelers"] {
            let r = client().get(format!("{b}{path}")).send().await.unwrap();
            let h = r.headers();
            assert!(
                h["content-security-policy"]
                    .to_str()
                    .unwrap()
                    .contains("default-src 'self'"),
                "{path}"
            );
            assert_eq!(h["x-content-type-options"], "nosniff", "{path}");
            assert_eq!(h["x-frame-options"], "DENY", "{path}");
            assert_eq!(h["referrer-policy"], "no-referrer", "{path}");
        }
        let invite = new_labeler(b, "Zoë").await;
        let r = client().get(format!("{b}{invite}")).send().await.unwrap();
        let cookie = r.headers()["set-cookie"].to_str().unwrap();
        assert!(!cookie.contains("Secure"), "{cookie}");
    }
    let server = start(&data, &["--secure-cookies"]);
    let b = &server.base;
    let invite = new_labeler(b, "Yan").await;
    let r = client().get(format!("{b}{invite}")).send().await.unwrap();
    let cookie = r.headers()["set-cookie"].to_str().unwrap();
    assert!(cookie.contains("; Secure"), "{cookie}");
}

/// A connection to a project's database, beside the server.
async fn db(data: &std::path::Path) -> sqlx::SqliteConnection {
    use sqlx::ConnectOptions;
    sqlx::sqlite::SqliteConnectOptions::new()
        .filename(data.join("pairlab.sqlite"))
        .connect()
        .await
        .unwrap()
}

/// Runs one SQL statement on a project's database (to age a row past its expiry).
async fn sql(data: &std::path::Path, statement: &str) {
    sqlx::query(statement)
        .execute(&mut db(data).await)
        .await
        .unwrap();
}

async fn sessions_of(data: &std::path::Path, name: &str) -> i64 {
    sqlx::query_scalar(
        "SELECT COUNT(*) FROM sessions s JOIN labelers l ON l.id = s.labeler_id WHERE l.name = ?1",
    )
    .bind(name)
    .fetch_one(&mut db(data).await)
    .await
    .unwrap()
}

#[tokio::test(flavor = "multi_thread")]
async fn access_can_be_taken_back_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let data = project(dir.path());
    let server = start(&data, &[]);
    let b = &server.base;
    let get_as = |token: String, path: &str| {
        let url = format!("{b}{path}");
        async move {
            client()
                .get(url)
                .bearer_auth(token)
                .send()
                .await
                .unwrap()
                .status()
                .as_u16()
        }
    };

    // A labeler disabled through the API fails on the very next request (no cache window),
    // and their invite stops working.
    let invite = new_labeler(b, "ann").await;
    let ann = Labeler::join(b, &invite).await;
    assert_eq!(ann.post("/label/queue", json!({})).await.0, 200);
    let (s, v) = api_post(b, "/api/v1/labelers/disable", json!({"name": "ann"})).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(ann.post("/label/queue", json!({})).await.0, 401);
    let r = client().get(format!("{b}{invite}")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 404);
    assert!(r.headers().get("set-cookie").is_none());
    // A new invite enables them again; the old link stays dead.
    let (s, v) = api_post(b, "/api/v1/labelers/invite", json!({"name": "ann"})).await;
    assert_eq!(s, 200, "{v}");
    let ann = Labeler::join(b, v["invite_path"].as_str().unwrap()).await;
    assert_eq!(ann.post("/label/queue", json!({})).await.0, 200);
    let r = client().get(format!("{b}{invite}")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 404);
    let (s, _) = api_post(b, "/api/v1/labelers/disable", json!({"name": "nobody"})).await;
    assert_eq!(s, 404);

    // Disabled from the command line, beside the running server: the same.
    let bob = Labeler::join(b, &new_labeler(b, "bob").await).await;
    assert_eq!(bob.post("/label/queue", json!({})).await.0, 200);
    ok(pairlab(&[
        "labeler",
        "disable",
        "--data",
        data.to_str().unwrap(),
        "bob",
    ]));
    assert_eq!(bob.post("/label/queue", json!({})).await.0, 401);

    // Sessions are capped per labeler: following an invite link 30 times keeps 10.
    let invite = new_labeler(b, "cyd").await;
    for _ in 0..30 {
        let r = client().get(format!("{b}{invite}")).send().await.unwrap();
        assert_eq!(r.status().as_u16(), 303);
    }
    assert_eq!(sessions_of(&data, "cyd").await, 10);
    // An expired invite does not open a session.
    sql(
        &data,
        "UPDATE labelers SET invite_expires_at = 1 WHERE name = 'cyd'",
    )
    .await;
    let r = client().get(format!("{b}{invite}")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 404);

    // Tokens: revoked through the API or the CLI, or expired, fail on their next request.
    for (name, how) in [
        ("api-revoked", "api"),
        ("cli-revoked", "cli"),
        ("expired", "age"),
    ] {
        let (s, v) = api_post(
            b,
            "/api/v1/tokens",
            json!({"name": name, "role": "reader", "expires_hours": 24}),
        )
        .await;
        assert_eq!(s, 201, "{v}");
        let t = v["token"].as_str().unwrap().to_string();
        assert_eq!(get_as(t.clone(), "/api/v1/pairs").await, 200);
        match how {
            "api" => {
                let (s, v) = api_post(b, "/api/v1/tokens/revoke", json!({"name": name})).await;
                assert_eq!((s, &v["revoked"]), (200, &json!(1)), "{v}");
            }
            "cli" => {
                ok(pairlab(&[
                    "token",
                    "revoke",
                    "--data",
                    data.to_str().unwrap(),
                    "--name",
                    name,
                ]));
            }
            _ => {
                sql(
                    &data,
                    &format!("UPDATE api_tokens SET expires_at = 1 WHERE name = '{name}'"),
                )
                .await
            }
        }
        assert_eq!(get_as(t, "/api/v1/pairs").await, 401, "{name}");
    }
    let (_, list) = api_get(b, "/api/v1/tokens").await;
    let listed: Vec<&str> = list
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["name"].as_str().unwrap())
        .collect();
    assert!(listed.contains(&"api-revoked") && listed.iter().all(|n| !n.is_empty()));
    assert!(
        list.as_array()
            .unwrap()
            .iter()
            .all(|t| t.get("token").is_none() && t.get("token_hash").is_none()),
        "secrets are never listed"
    );
    drop(server);

    // An --admin-token lives only while the flag is given.
    let mut plain = std::process::Command::new(env!("CARGO_BIN_EXE_pairlab"))
        .args(["serve", "--bind", "127.0.0.1:0", "--data"])
        .arg(&data)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(plain.stdout.take().unwrap()));
    let base = loop {
        let l = lines.next().unwrap().unwrap();
        if let Some(u) = l.strip_prefix("listening on ") {
            break u.trim().to_string();
        }
    };
    let r = client()
        .get(format!("{base}/api/v1/pairs"))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    let _ = plain.kill();
    let _ = plain.wait();
    assert_eq!(
        r.status().as_u16(),
        401,
        "the old --admin-token still works"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn repeats_come_well_after_their_originals() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    // Every pair repeated: 4 originals and 4 repeats, one label each.
    ok(pairlab(&[
        "pairs",
        "add",
        "--data",
        data.to_str().unwrap(),
        "--trajectories",
        template_rollouts().to_str().unwrap(),
        "--repeat-fraction",
        "1",
        "--gold-fraction",
        "0",
        "--preset",
        "fast",
        "--width",
        "64",
        "--height",
        "64",
    ]));
    let server = start(
        &data,
        &["--repeat-gap-pairs", "3", "--repeat-gap-minutes", "60"],
    );
    let b = &server.base;
    let ann = Labeler::join(b, &new_labeler(b, "ann").await).await;
    let mut answered = 0;
    loop {
        let q = ann.queue().await;
        let Some(a) = q.first() else { break };
        assert_eq!(ann.answer(a["id"].as_str().unwrap(), "left").await.0, 200);
        answered += 1;
    }
    // With a gap of 3 pairs, 4 groups of 2 can always be ordered; at least 7 of the 8 are
    // handed out before a remaining repeat waits for its time gap.
    assert!(answered >= 7, "{answered} answered");
    let (_, stats) = api_get(b, "/api/v1/stats").await;
    let spacing = &stats["quality"]["overall"]["repeat_spacing"];
    assert!(spacing["n"].as_u64().unwrap() >= 3, "{spacing}");
    assert!(
        spacing["min_labels_between"].as_u64().unwrap() >= 3,
        "a repeat came within 3 pairs of its original: {spacing}"
    );
}
