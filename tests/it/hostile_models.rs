//! Hostile models against the real server and binary: an uploaded MJCF document can read no
//! file of the server's (and its refusal does not tell which exist), cannot take the server
//! down (sizes refused before compiling, the compile in a child process under memory and time
//! limits that is killed when the client leaves), and must have a sane timestep; `models add`
//! reads files only under the model's own directory, and never blocks on a FIFO.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common::*;

/// A server on an empty data dir, with `env` set on its process.
fn serve(dir: &Path, env: &[(&str, &str)]) -> Server {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_pairlab"));
    cmd.envs(env.iter().copied());
    start_command(cmd, &dir.join("data"), &["--workers", "0"])
}

async fn upload(base: &str, name: &str, xml: &str) -> (u16, Value) {
    json(
        client()
            .post(format!("{base}/api/v1/models?name={name}"))
            .bearer_auth(ADMIN)
            .body(xml.to_string())
            .send()
            .await
            .unwrap(),
    )
    .await
}

fn message(v: &Value) -> String {
    v["error"]["message"]
        .as_str()
        .unwrap_or_default()
        .to_string()
}

/// A one-joint arm with `extra` inside `<mujoco>`.
fn arm(extra: &str) -> String {
    format!(
        r#"<mujoco>{extra}<worldbody><body><joint name="j" type="hinge"/><geom size="0.1"/></body></worldbody><actuator><motor joint="j"/></actuator></mujoco>"#
    )
}

/// The `models compile-child` processes now running for data dir `data`.
fn compile_children(data: &Path) -> usize {
    let data = data.display().to_string();
    std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| std::fs::read(e.ok()?.path().join("cmdline")).ok())
        .filter(|c| {
            let c = String::from_utf8_lossy(c);
            c.contains("compile-child") && c.contains(&data)
        })
        .count()
}

#[tokio::test]
async fn an_uploaded_model_reads_no_server_file_and_its_refusal_tells_nothing_about_them() {
    let dir = tempfile::tempdir().unwrap();
    let secret = dir.path().join("secret.xml");
    std::fs::write(
        &secret,
        r#"<mujocoinclude><worldbody><body name="SECRET"/></worldbody></mujocoinclude>"#,
    )
    .unwrap();
    let server = serve(dir.path(), &[]);
    let b = &server.base;
    let (s, v) = upload(b, "fine", &arm("")).await;
    assert_eq!(s, 201, "a self-contained model is registered: {v}");
    let secret = secret.display().to_string();
    let missing = dir.path().join("missing.xml").display().to_string();
    let hostile = [
        arm(&format!(r#"<include file="{secret}"/>"#)),
        arm(&format!(r#"<include file="{missing}"/>"#)),
        arm(r#"<include file="../../../../../../etc/hostname"/>"#),
        arm(
            r#"<compiler assetdir="/"/><asset><texture name="t" type="2d" file="etc/hostname"/></asset>"#,
        ),
        arm(r#"<asset><mesh name="m" file="/etc/hostname"/></asset>"#),
        arm(r#"<asset><hfield name="h" file="/etc/hostname"/></asset>"#),
        arm(r#"<asset><texture name="t" type="cube" fileleft="/etc/hostname"/></asset>"#),
        arm(r#"<asset><skin file="/etc/hostname"/></asset>"#),
    ];
    let mut said = Vec::new();
    for (i, xml) in hostile.iter().enumerate() {
        let (s, v) = upload(b, &format!("hostile{i}"), xml).await;
        assert_eq!(s, 422, "{xml}: {v}");
        let m = message(&v);
        assert!(m.contains("self-contained"), "{xml}: {m}");
        assert!(!m.contains("SECRET") && !m.contains("opening file"), "{m}");
        said.push(m);
    }
    // An existing file and a missing one get the same answer, but for the path itself.
    assert_eq!(
        said[0].replace(&secret, "P"),
        said[1].replace(&missing, "P")
    );
    let (_, list) = api_get(b, "/api/v1/models").await;
    let names: Vec<&str> = list
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| m["source"] == "registered")
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["fine"], "nothing hostile registered");
    let left: Vec<_> = std::fs::read_dir(server.data.join("models"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(left, ["fine"], "no staging directory left behind");
}

#[tokio::test]
async fn a_model_upload_cannot_take_the_server_down() {
    let dir = tempfile::tempdir().unwrap();
    // A compile may use 512 MiB: a model whose simulation arena needs 900 MiB is within the
    // document's limits but not the compiler's.
    let server = serve(dir.path(), &[("PAIRLAB_MODEL_COMPILE_MIB", "512")]);
    let b = &server.base;
    let bombs = [
        (
            arm(r#"<asset><hfield name="h" nrow="20000" ncol="20000" size="1 1 1 1"/></asset>"#),
            "height-field cells; the limit is 4194304",
        ),
        (
            r#"<mujoco><worldbody><replicate count="1000" offset="1 0 0"><replicate count="1000" offset="0 1 0"><body><geom size=".1"/></body></replicate></replicate></worldbody></mujoco>"#.to_string(),
            "1000000 bodies; the limit is 10000",
        ),
        (
            arm(r#"<worldbody><flexcomp name="f" type="grid" count="1000 1000 1" spacing=".01 .01 .01" radius=".001"/></worldbody>"#),
            "flex vertices",
        ),
        (
            arm(r#"<asset><texture name="t" type="2d" builtin="checker" width="60000" height="60000"/></asset>"#),
            "texture pixels",
        ),
        (arm(r#"<size memory="100G"/>"#), "arena bytes"),
        (arm(r#"<size memory="900M"/>"#), "512 MiB"),
    ];
    for (i, (xml, want)) in bombs.iter().enumerate() {
        let t0 = Instant::now();
        let (s, v) = upload(b, &format!("bomb{i}"), xml).await;
        assert_eq!(s, 422, "{want}: {v}");
        let m = message(&v);
        assert!(m.contains(want), "{want}: {m}");
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{want}: {:?}",
            t0.elapsed()
        );
        let (s, _) = api_get(b, "/api/v1/stats").await;
        assert_eq!(s, 200, "the server still answers after {want}");
    }
    assert_eq!(compile_children(&server.data), 0);
}

#[tokio::test]
async fn a_compile_over_its_time_is_stopped_and_one_whose_client_left_is_killed() {
    let dir = tempfile::tempdir().unwrap();
    let server = serve(dir.path(), &[("PAIRLAB_MODEL_COMPILE_SECONDS", "1")]);
    let b = &server.base;
    // Within every size limit, but its compile takes seconds: a 100 x 100 flex grid (~8 s on
    // this machine; 150 x 150: over a minute).
    let flex = |n: usize| {
        arm(&format!(
            r#"<worldbody><flexcomp name="f" type="grid" count="{n} {n} 1" spacing=".01 .01 .01" radius=".001"/></worldbody>"#
        ))
    };
    let slow = flex(100);
    let t0 = Instant::now();
    let (s, v) = upload(b, "slow", &slow).await;
    assert_eq!(s, 422, "{v}");
    assert!(message(&v).contains("longer than the limit of 1 s"), "{v}");
    assert!(t0.elapsed() < Duration::from_secs(30));
    drop(server);
    // Without the time limit, a client that gives up takes the compile with it.
    let dir = tempfile::tempdir().unwrap();
    let server = serve(dir.path(), &[]);
    // Two at once: one compiles, the other waits its turn.
    let requests: Vec<_> = ["slow", "slow2"]
        .iter()
        .map(|name| {
            tokio::spawn(
                client()
                    .post(format!("{}/api/v1/models?name={name}", server.base))
                    .bearer_auth(ADMIN)
                    .body(flex(150))
                    .timeout(Duration::from_secs(4))
                    .send(),
            )
        })
        .collect();
    let t0 = Instant::now();
    while compile_children(&server.data) == 0 && t0.elapsed() < Duration::from_secs(4) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut most = 0;
    while t0.elapsed() < Duration::from_secs(3) {
        most = most.max(compile_children(&server.data));
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(most, 1, "one compile at a time, and it ran");
    for r in requests {
        assert!(r.await.unwrap().is_err(), "the client gave up first");
    }
    let t0 = Instant::now();
    while compile_children(&server.data) > 0 && t0.elapsed() < Duration::from_secs(5) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(
        compile_children(&server.data),
        0,
        "the compile ended with its request"
    );
}

#[tokio::test]
async fn timesteps_and_frame_rates_must_be_sane() {
    let dir = tempfile::tempdir().unwrap();
    let server = serve(dir.path(), &[]);
    let b = &server.base;
    for (i, ts) in ["0", "1e-9", "-1", "nan", "inf"].iter().enumerate() {
        let (s, v) = upload(
            b,
            &format!("ts{i}"),
            &arm(&format!(r#"<option timestep="{ts}"/>"#)),
        )
        .await;
        assert_eq!(s, 422, "timestep {ts}: {v}");
        assert!(message(&v).contains("timestep"), "{ts}: {v}");
    }
    // 0.0001 s x 5 = 0.5 ms a step: a 2,000 fps video.
    let (s, v) = upload(b, "fast", &arm(r#"<option timestep="0.0001"/>"#)).await;
    assert_eq!(s, 422, "{v}");
    assert!(message(&v).contains("1000 frames a second"), "{v}");
    let (s, v) = upload(b, "ok", &arm(r#"<option timestep="0.004"/>"#)).await;
    assert_eq!(s, 201, "{v}");
}

#[test]
fn models_add_reads_only_regular_files_under_the_models_directory() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let d = data.to_str().unwrap();
    let robot = dir.path().join("robot");
    std::fs::create_dir_all(&robot).unwrap();
    std::fs::write(
        dir.path().join("outside.xml"),
        r#"<mujocoinclude><worldbody><body name="OUTSIDE"/></worldbody></mujocoinclude>"#,
    )
    .unwrap();
    std::os::unix::fs::symlink(dir.path().join("outside.xml"), robot.join("link.xml")).unwrap();
    let fifo = robot.join("fifo.xml");
    assert!(
        Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    let add = |name: &str, xml: &str| {
        let f = robot.join(format!("model-{name}.xml"));
        std::fs::write(&f, xml).unwrap();
        let t0 = Instant::now();
        let o = pairlab(&["models", "add", "--data", d, name, f.to_str().unwrap()]);
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{name}: {:?}",
            t0.elapsed()
        );
        o
    };
    for (name, xml, want) in [
        (
            "abs",
            arm(r#"<include file="/etc/hostname"/>"#),
            "relative path",
        ),
        (
            "up",
            arm(r#"<include file="../outside.xml"/>"#),
            "relative path",
        ),
        (
            "link",
            arm(r#"<include file="link.xml"/>"#),
            "outside the model's directory",
        ),
        (
            "fifo",
            arm(r#"<include file="fifo.xml"/>"#),
            "not a regular file",
        ),
        ("dir", arm(r#"<compiler assetdir="/"/>"#), "relative path"),
        (
            "big",
            arm(r#"<asset><hfield name="h" nrow="20000" ncol="20000" size="1 1 1 1"/></asset>"#),
            "height-field cells",
        ),
    ] {
        let o = add(name, &xml);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{name}: {err}");
        assert!(err.contains(want), "{name}: {err}");
    }
    // The model file itself must be a regular file.
    let o = pairlab(&["models", "add", "--data", d, "pipe", fifo.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a regular file"));
    // A file under its directory is read and compiled in.
    std::fs::write(
        robot.join("part.xml"),
        r#"<mujocoinclude><worldbody><body pos="1 0 0"><geom size=".1"/></body></worldbody></mujocoinclude>"#,
    )
    .unwrap();
    let o = add("good", &arm(r#"<include file="part.xml"/>"#));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = pairlab(&["models", "list", "--data", d, "--json"]);
    let listed = String::from_utf8_lossy(&o.stdout);
    assert!(listed.contains(r#""name":"good""#), "{listed}");
}
