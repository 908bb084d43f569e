//! The labeling page in a real headless Chromium (Debian's, driven by playwright-core): a
//! labeler opens their invite link, both videos play under the shared controls, keys '1' and
//! '2' record the trajectories on the sides shown, undo works, and the export holds exactly
//! what was pressed.

use crate::common::*;
use serde_json::Value;

/// Runs a tests/browser script with node; returns its stdout as JSON (the run must succeed).
async fn node(script: &'static str, args: Vec<String>) -> Value {
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new("node")
            .arg(format!(
                "{}/tests/browser/{script}",
                env!("CARGO_MANIFEST_DIR")
            ))
            .args(args)
            .output()
            .expect("node (make setup installs it)")
    })
    .await
    .unwrap();
    assert!(
        out.status.success(),
        "browser run failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Where the browser scripts save screenshots, if asked (PAIRLAB_SCREENSHOTS=docs/img).
fn screenshot(name: &str) -> Option<String> {
    std::env::var("PAIRLAB_SCREENSHOTS")
        .ok()
        .map(|d| format!("{d}/{name}"))
}

#[tokio::test(flavor = "multi_thread")]
async fn a_labeler_labels_with_the_keyboard_in_chromium() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let base = server.base.clone();
    let invite = new_labeler(&base, "ann").await;
    let mut args = vec![base, invite];
    args.extend(screenshot("label.png"));
    let report = node("label.mjs", args).await;
    assert_eq!(report["errors"], serde_json::json!([]), "{report}");
    assert_eq!(report["progress"], format!("3 done · {} to go", PAIRS - 3));
    let shown = report["shown"].as_array().unwrap();
    assert_eq!(shown.len(), 3);

    // What was recorded: one live label per pair shown (the undone one kept aside).
    let base = &server.base;
    let (_, labels) = api_get(base, "/api/v1/labels").await;
    let labels = labels["items"].as_array().unwrap();
    assert_eq!(labels.len(), 3);
    let (_, stats) = api_get(base, "/api/v1/stats").await;
    assert_eq!(stats["counts"]["labels_undone"], 1);
    let exported = export(base, "format=pairlab").await;
    assert_eq!(exported.len(), 3);
    for ((s, label), rec) in shown.iter().zip(labels).zip(&exported) {
        let key = s["key"].as_str().unwrap();
        assert_eq!(label["key"], key);
        assert_eq!(label["choice"], if key == "1" { "left" } else { "right" });
        // The chosen trajectory's video is the one the browser showed on the pressed side.
        let (_, chosen) = api_get(
            base,
            &format!("/api/v1/trajectories/{}", label["chosen_traj"]),
        )
        .await;
        let pressed_side = if key == "1" { &s["left"] } else { &s["right"] };
        let other_side = if key == "1" { &s["right"] } else { &s["left"] };
        assert_eq!(&chosen["video"], pressed_side, "{s} {chosen}");
        assert_ne!(&chosen["video"], other_side);
        assert_eq!(
            rec["shown_left"],
            if key == "1" { "chosen" } else { "rejected" }
        );
        assert!(label["decision_ms"].as_i64().unwrap() > 0);
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn the_labeling_page_has_help_frame_steps_a_saved_state_a_narrow_layout_and_dark_mode() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let base = server.base.clone();
    let invite = new_labeler(&base, "bea").await;
    let mut args = vec![base, invite];
    args.extend(std::env::var("PAIRLAB_SCREENSHOTS").ok());
    let r = node("label_ux.mjs", args).await;
    assert_eq!(r["errors"], serde_json::json!([]), "{r}");
    // The overlay: open on `?`, focus inside, every key listed, closed by Escape.
    let help = &r["help"];
    assert_eq!(help["open"], true, "{help}");
    assert_eq!(help["focusInside"], true, "{help}");
    assert_eq!(help["closed"], true, "{help}");
    let text = help["text"].as_str().unwrap();
    for k in ["1", "2", "Space", ",", ".", "Backspace", "Esc"] {
        assert!(text.contains(k), "{k} missing from the overlay: {text}");
    }
    // Frame steps: paused, both clips together, one frame (Pusher's 20 fps) per press.
    let frame = r["frame"].as_f64().unwrap();
    assert!((frame - 0.05).abs() < 0.002, "frame {frame}");
    let t: Vec<(f64, f64, bool)> = r["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["left"].as_f64().unwrap(),
                s["right"].as_f64().unwrap(),
                s["paused"].as_bool().unwrap(),
            )
        })
        .collect();
    for (k, (l, rt, paused)) in t.iter().enumerate() {
        assert!(*paused, "step {k}: {t:?}");
        assert!((l - rt).abs() < 0.03, "step {k}: the clips apart {t:?}");
    }
    for (k, want) in [(1, 1.0), (2, 2.0), (3, 1.0)] {
        let moved = (t[k].0 - t[0].0) / frame;
        assert!(
            (moved - want).abs() < 0.2,
            "after press {k}: {moved} frames, want {want}: {t:?}"
        );
    }
    assert!(
        r["saved"].as_str().unwrap().starts_with("Saved (1 done)"),
        "{r}"
    );
    // Narrow: stacked (right below left, same x), full width, no sideways scrolling.
    let n = &r["narrow"];
    assert!(
        n["right"]["y"].as_f64()
            >= Some(n["left"]["y"].as_f64().unwrap() + n["left"]["h"].as_f64().unwrap()),
        "{n}"
    );
    assert_eq!(n["left"]["x"], n["right"]["x"], "{n}");
    assert!(n["left"]["w"].as_f64().unwrap() > 500.0, "{n}");
    assert_eq!(n["scrollX"], false, "{n}");
    let w = &r["wide"];
    assert_eq!(
        w["left"]["y"], w["right"]["y"],
        "side by side when wide: {w}"
    );
    // Dark mode: a dark background with light text when the system asks for it.
    assert_eq!(r["light"]["body"], "rgb(244, 244, 242)", "{r}");
    assert_eq!(r["dark"]["body"], "rgb(22, 24, 28)", "{r}");
    assert_eq!(r["dark"]["text"], "rgb(230, 230, 230)", "{r}");
    let a = &r["a11y"];
    assert_eq!(a["status"], "polite");
    assert_eq!(a["progress"], "polite");
    assert_eq!(
        a["stepLabels"],
        serde_json::json!(["one frame back", "one frame forward"])
    );
    // The answer given was stored once.
    let (_, labels) = api_get(&server.base, "/api/v1/labels").await;
    assert_eq!(labels["items"].as_array().unwrap().len(), 1);
}

#[tokio::test(flavor = "multi_thread")]
async fn the_admin_page_launches_a_job_and_its_progress_bar_moves() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let base = server.base.clone();
    let policy =
        std::fs::canonicalize(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/pusher-bc")).unwrap();
    let mut args = vec![base, ADMIN.to_string(), policy.display().to_string()];
    args.extend(screenshot("admin.png"));
    let report = node("admin.mjs", args).await;
    assert_eq!(report["errors"], serde_json::json!([]), "{report}");
    assert!(report["second"].as_f64().unwrap() > report["first"].as_f64().unwrap());
    // The header follows the launched job: running, then cancelled, as its table row.
    let status = &report["status"];
    assert!(
        status["running"].as_str().unwrap().ends_with(" running")
            && status["cancelled"]
                .as_str()
                .unwrap()
                .ends_with(" cancelled"),
        "{status}"
    );
    // The results table downloads: the active-learning job's evaluations, by env.
    let table = &report["table"];
    assert_eq!(table["md"]["name"], "results.md", "{table}");
    assert_eq!(table["csv"]["name"], "results.csv", "{table}");
    let md = table["md"]["text"].as_str().unwrap();
    let md_rows = md
        .lines()
        .filter(|l| l.starts_with("| Pusher-v5 |"))
        .count();
    assert!(md_rows >= 2 && md.contains(" ± "), "{md}");
    let csv = table["csv"]["text"].as_str().unwrap();
    assert!(csv.starts_with("env,policy,checkpoint,"), "{csv}");
    assert_eq!(csv.lines().count(), md_rows + 1, "{csv}");
    // The active-learning curve: 2 strategies x (seed pairs + 1 round) points, each with its
    // CI bar, a legend naming both strategies, values on hover.
    let curve = &report["curve"];
    assert_eq!(curve["points"], 4, "{curve}");
    assert_eq!(curve["bars"], 4, "{curve}");
    let legend = curve["legend"].to_string();
    assert!(
        legend.contains("random") && legend.contains("uncertainty"),
        "{curve}"
    );
    assert!(curve["hover"].as_str().unwrap().contains(" ± "), "{curve}");
    // The rendered batch's contact sheet shows on the page: two pairs in a row.
    let sheet = &report["sheet"];
    assert_eq!(sheet["visible"], true, "{sheet}");
    assert_eq!(sheet["width"], 2 * 324 + 3 * 12, "{sheet}");
    assert!(
        sheet["caption"]
            .as_str()
            .unwrap()
            .contains("contact sheet of batch"),
        "{sheet}"
    );
    // Access from the page: the labeler it added has an invite and was disabled by a click.
    assert_eq!(report["access"]["invite"], true, "{report}");
    let (_, people) = api_get(&server.base, "/api/v1/labelers").await;
    assert_eq!(people[0]["name"], "zed");
    assert_eq!(people[0]["disabled"], true);
    let (_, jobs) = api_get(&server.base, "/api/v1/jobs").await;
    assert_eq!(jobs[2]["kind"], "train_ppo");
    assert_eq!(jobs[2]["params"]["steps"], 3_000_000);
    assert_eq!(jobs[2]["state"], "cancelled");
    assert_eq!(jobs[1]["kind"], "active_learning");
    assert_eq!(
        jobs[1]["params"]["strategies"],
        serde_json::json!(["random", "uncertainty"])
    );
    assert_eq!(jobs[0]["kind"], "generate_pairs");
    assert_eq!(jobs[0]["params"]["pairs"], 2);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_segment_project_is_labeled_in_chromium_and_trained() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    ok(pairlab(&[
        "pairs",
        "add",
        "--data",
        data.to_str().unwrap(),
        "--trajectories",
        template_rollouts().to_str().unwrap(),
        "--repeat-fraction",
        "0",
        "--segment",
        "10",
    ]));
    let server = start(&data, &[]);
    let base = server.base.clone();
    let invite = new_labeler(&base, "cy").await;
    let mut args = vec![base, invite];
    args.extend(screenshot("label-segment.png"));
    let r = node("label_segment.mjs", args).await;
    assert_eq!(r["errors"], serde_json::json!([]), "{r}");
    let shown = r["shown"].as_array().unwrap();
    assert_eq!(shown.len(), PAIRS, "{r}");
    // ("to go" comes from counts up to 2 s old.)
    assert!(
        r["progress"]
            .as_str()
            .unwrap()
            .starts_with(&format!("{PAIRS} done")),
        "{r}"
    );
    let b = &server.base;
    let exported = export(b, "format=pairlab").await;
    assert_eq!(exported.len(), PAIRS);
    for (s, rec) in shown.iter().zip(&exported) {
        // The page says which steps the clips show, and they are 11 states (10 steps) at 20 fps.
        let w = &rec["segment"];
        let (from, to) = (w[0].as_u64().unwrap(), w[1].as_u64().unwrap());
        assert_eq!(to - from, 10, "{rec}");
        assert_eq!(s["hidden"], false, "{s}");
        let text = s["text"].as_str().unwrap();
        assert!(
            text.contains(&format!("steps {from}–{to}")),
            "{text} for {w}"
        );
        for d in s["durations"].as_array().unwrap() {
            assert!((d.as_f64().unwrap() - 0.55).abs() < 0.03, "{s}");
        }
        // What was pressed is what was stored.
        let chosen_left = rec["shown_left"] == "chosen";
        assert_eq!(chosen_left, s["key"] == "1", "{s} {}", rec["shown_left"]);
    }
    let base_policy = crate::jobs::small_base(dir.path());
    let id = crate::jobs::launch(
        b,
        "train_dpo",
        serde_json::json!({"base": base_policy, "epochs": 1, "eval_episodes": 2, "final_eval_episodes": 2}),
    )
    .await;
    let v = wait_job(b, id, 180).await;
    assert_eq!(v["job"]["state"], "succeeded", "{v}");
    assert!(
        v["logs"]
            .as_array()
            .unwrap()
            .iter()
            .any(|l| l["line"].as_str().unwrap().contains("4 preference records")),
        "{v}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_projects_instructions_and_example_open_on_the_first_visit_and_on_i() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let d = data.to_str().unwrap();
    let r = template_rollouts();
    let text = dir.path().join("reach.txt");
    std::fs::write(
        &text,
        "Push the white puck onto the red goal.\n\nIgnore how the arm moves.",
    )
    .unwrap();
    ok(pairlab(&[
        "project",
        "add",
        "--data",
        d,
        "reach",
        "--env",
        "Pusher-v5",
        "--question",
        "Which arm gets the puck closer to the goal?",
        "--instructions",
        text.to_str().unwrap(),
    ]));
    ok(pairlab(&[
        "project",
        "example",
        "--data",
        d,
        "reach",
        "--kind",
        "bad",
        "--trajectories",
        r.to_str().unwrap(),
        "--caption",
        "never touches the puck",
    ]));
    ok(pairlab(&[
        "pairs",
        "add",
        "--data",
        d,
        "--trajectories",
        r.to_str().unwrap(),
        "--project",
        "reach",
    ]));
    let server = start(&data, &[]);
    let base = server.base.clone();
    let (s, v) = api_post(
        &base,
        "/api/v1/labelers",
        serde_json::json!({"name": "dee", "project": "reach"}),
    )
    .await;
    assert_eq!(s, 201, "{v}");
    let mut args = vec![base, v["invite_path"].as_str().unwrap().to_string()];
    args.extend(screenshot("label-instructions.png"));
    let r = node("label_project.mjs", args).await;
    assert_eq!(r["errors"], serde_json::json!([]), "{r}");
    assert_eq!(
        r["first"], true,
        "open by themselves on the first visit: {r}"
    );
    assert_eq!(r["question"], "Which arm gets the puck closer to the goal?");
    let text = r["dialog"]["text"].as_str().unwrap();
    for want in [
        "Instructions: reach",
        "Push the white puck onto the red goal.",
        "Ignore how the arm moves.",
        "Bad: never touches the puck",
    ] {
        assert!(text.contains(want), "{want:?} missing from {text:?}");
    }
    assert_eq!(r["dialog"]["focusInside"], true, "{r}");
    assert_eq!(r["dialog"]["examples"], serde_json::json!(["example bad"]));
    assert_eq!(
        r["answeredWhileOpen"], 0,
        "keys do not answer behind the dialog"
    );
    assert_eq!(r["closedByI"], true);
    assert_eq!(r["reopened"], true);
    assert_eq!(r["closedByEsc"], true);
    assert_eq!(r["openOnSecondVisit"], false, "{r}");
    let (_, labels) = api_get(&server.base, "/api/v1/labels?project=reach").await;
    assert_eq!(labels["items"].as_array().unwrap().len(), 1);
}

#[tokio::test(flavor = "multi_thread")]
async fn the_admin_page_makes_projects_and_browses_pairs_with_their_clips_and_labels() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let b = &server.base;
    // One pair labeled by ann (through the labeling calls).
    let ann = Labeler::join(b, &new_labeler(b, "ann").await).await;
    let a = ann.queue().await;
    let (s, v) = ann.answer(a[0]["id"].as_str().unwrap(), "right").await;
    assert_eq!(s, 200, "{v}");
    let mut args = vec![b.clone(), ADMIN.to_string()];
    args.extend(screenshot("admin-pairs.png"));
    let r = node("admin_pairs.mjs", args).await;
    assert_eq!(r["errors"], serde_json::json!([]), "{r}");
    let projects = r["projects"].as_array().unwrap();
    assert!(
        projects.iter().any(|p| p
            .as_str()
            .unwrap()
            .contains("Which arm gets the puck closer?")),
        "{r}"
    );
    assert!(r["eve"].as_str().unwrap().contains("reach"), "{r}");
    // The model from the upload form: listed, stored in the data dir, a project's env.
    let row = r["modelRow"].as_str().unwrap();
    assert!(
        row.contains("swing") && row.contains("registered") && row.contains("40"),
        "{r}"
    );
    assert!(r["modelProject"].as_str().unwrap().contains("swing"), "{r}");
    assert!(server.data.join("models/swing/model.mjb").is_file());
    let (_, labelers) = api_get(b, "/api/v1/labelers").await;
    let eve = labelers
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["name"] == "eve")
        .unwrap();
    let (_, projects) = api_get(b, "/api/v1/projects").await;
    let reach = projects
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "reach")
        .unwrap();
    assert_eq!(eve["project_id"], reach["id"], "{labelers} {projects}");
    assert_eq!(r["all"], PAIRS, "{r}");
    assert!(r["labeledRow"].as_str().unwrap().contains("1 of 2"), "{r}");
    let view = &r["view"];
    assert!(
        view["title"].as_str().unwrap().contains("100% agree"),
        "{r}"
    );
    let labels = view["labels"].as_array().unwrap();
    assert_eq!(labels.len(), 1, "{r}");
    assert!(labels[0].as_str().unwrap().starts_with("ann"), "{r}");
}

#[tokio::test(flavor = "multi_thread")]
async fn a_users_own_model_is_labeled_in_chromium_as_a_built_in_env_is() {
    let dir = tempfile::tempdir().unwrap();
    let arm = crate::models::arm_project(dir.path(), None);
    let server = start(&arm.data, &[]);
    let base = server.base.clone();
    let invite = new_labeler(&base, "dee").await;
    let mut args = vec![base, invite];
    args.extend(screenshot("label-model.png"));
    let report = node("label.mjs", args).await;
    assert_eq!(report["errors"], serde_json::json!([]), "{report}");
    let shown = report["shown"].as_array().unwrap();
    assert_eq!(shown.len(), 3, "{report}");
    // What was pressed is what was stored, for the model's trajectories.
    let b = &server.base;
    let exported = export(b, "format=pairlab").await;
    assert_eq!(exported.len(), 3);
    for (s, rec) in shown.iter().zip(&exported) {
        assert_eq!(rec["chosen"]["trajectory"]["env_id"], "arm", "{rec}");
        let chosen_left = rec["shown_left"] == "chosen";
        assert_eq!(chosen_left, s["key"] == "1", "{s} {}", rec["shown_left"]);
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn the_admin_page_starts_pauses_resumes_and_stops_a_loop() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(&project(dir.path()), &[]);
    let policy =
        std::fs::canonicalize(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/pusher-bc")).unwrap();
    let policy = policy.display().to_string();
    let mut args = vec![server.base.clone(), ADMIN.to_string(), policy.clone()];
    args.extend(screenshot("admin-loop.png"));
    let r = node("admin_loop.mjs", args).await;
    assert_eq!(r["errors"], serde_json::json!([]), "{r}");
    assert_eq!(r["kind"], "train_dpo", "the launch form opens on DPO: {r}");
    assert!(r["empty"].as_str().unwrap().contains("no loop yet"), "{r}");
    assert!(
        r["refused"].as_str().unwrap().contains("/no/such/policy"),
        "{r}"
    );
    assert!(
        r["state"]["started"].as_str().unwrap().contains("1 of 2"),
        "{r}"
    );
    assert_eq!(r["state"]["pause"], "loop 1 paused", "{r}");
    assert_eq!(r["state"]["resume"], "loop 1 running", "{r}");
    assert_eq!(r["state"]["stop"], "loop 1 stopped", "{r}");
    assert_eq!(r["buttonsLeft"], 0, "a stopped loop has no controls: {r}");
    assert_eq!(r["rounds"], 1, "{r}");
    assert_eq!(r["offeredBase"], policy, "{r}");
    // The page's loop is the server's.
    let (_, v) = api_get(&server.base, "/api/v1/loops/1").await;
    assert_eq!(v["state"], "stopped");
    assert_eq!(v["config"]["labels_per_round"], 4);
    assert_eq!(v["config"]["strategy"], "gap");
}
