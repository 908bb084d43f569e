//! `pairlab import minari`: real Minari 0.5.4 datasets (tests/fixtures/minari, made by
//! scripts/make_minari_fixture.py) become trajectory files that equal, to the bit, what the
//! recording script gave and got from Gymnasium; damaged copies are refused with the file, the
//! episode and the problem named, and nothing is written; `train bc` learns from the result.

use crate::common::{ok, pairlab};
use std::path::{Path, PathBuf};

use hdf5_metno as hdf5;
use pairlab::data::minari::{MinariError, read_dataset};
use pairlab::data::trajectory::{Actions, Trajectory, read_jsonl};
use pairlab::sim::{Action, EnvId, EnvSpec};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/minari")
}

#[derive(serde::Deserialize)]
struct Expected {
    seed: u64,
    observations: Vec<Vec<f64>>,
    actions: Vec<Vec<f64>>,
    rewards: Vec<f64>,
    terminations: Vec<bool>,
    truncations: Vec<bool>,
}

fn expected(dataset: &str) -> Vec<Expected> {
    let gz = std::fs::File::open(fixtures().join("expected.json.gz")).unwrap();
    let mut text = String::new();
    std::io::Read::read_to_string(&mut flate2::read::GzDecoder::new(gz), &mut text).unwrap();
    let mut all: std::collections::HashMap<String, Vec<Expected>> =
        serde_json::from_str(&text).unwrap();
    all.remove(dataset).unwrap()
}

fn bits(rows: &[Vec<f64>]) -> Vec<Vec<u64>> {
    rows.iter().map(|r| bits1(r)).collect()
}

fn bits1(v: &[f64]) -> Vec<u64> {
    v.iter().map(|v| v.to_bits()).collect()
}

type Rows = Vec<Vec<f64>>;

/// The imported arrays equal what the recording script passed to and got from Gymnasium.
fn assert_matches(got: &[Trajectory], want: &[Expected], dataset_id: &str) {
    assert_eq!(got.len(), want.len());
    for (i, (t, e)) in got.iter().zip(want).enumerate() {
        let env = if dataset_id.starts_with("humanoid") {
            EnvId::HumanoidV5
        } else {
            EnvId::PusherV5
        };
        assert_eq!(t.env_id, env);
        assert_eq!(t.seed, e.seed, "episode {i}");
        assert_eq!(bits(&t.observations), bits(&e.observations), "episode {i}");
        let Actions::Box(a) = &t.actions else {
            panic!("episode {i}: Box actions expected")
        };
        let want_a: Vec<Vec<u32>> = e
            .actions
            .iter()
            .map(|r| r.iter().map(|v| (*v as f32).to_bits()).collect())
            .collect();
        let got_a: Vec<Vec<u32>> = a
            .iter()
            .map(|r| r.iter().map(|v| v.to_bits()).collect())
            .collect();
        assert_eq!(got_a, want_a, "episode {i}");
        assert_eq!(bits1(&t.rewards), bits1(&e.rewards));
        assert_eq!(t.terminated, *e.terminations.last().unwrap());
        assert_eq!(t.truncated, *e.truncations.last().unwrap());
        assert_eq!(t.policy, format!("minari:{dataset_id}"));
        // The observations start with (part of) qpos and qvel: the states belong to the data.
        // Pusher: qpos[:7], qvel[:7]; Humanoid: qpos[2:] (no x, y), then qvel.
        for (k, o) in t.observations.iter().enumerate() {
            if env == EnvId::PusherV5 {
                assert_eq!(o[..7], t.qpos[k][..7], "episode {i}, row {k}");
                assert_eq!(o[7..14], t.qvel[k][..7], "episode {i}, row {k}");
            } else {
                assert_eq!(o[..22], t.qpos[k][2..], "episode {i}, row {k}");
                assert_eq!(o[22..45], t.qvel[k][..], "episode {i}, row {k}");
            }
        }
        assert_eq!(t.qpos0, t.qpos[0]);
        t.validate().unwrap();
    }
}

/// An independent replay in pairlab's own Pusher: states and reward terms after every step.
fn replay(t: &Trajectory) -> (Rows, Rows, Rows) {
    let mut env = EnvSpec::new(t.env_id).build().unwrap();
    env.reset(t.seed);
    let s = env.state();
    let (mut qpos, mut qvel, mut terms) = (vec![s.qpos], vec![s.qvel], Vec::new());
    let Actions::Box(actions) = &t.actions else {
        panic!()
    };
    for a in actions {
        let step = env.step(Action::Box(a)).unwrap();
        terms.push(step.terms);
        let s = env.state();
        qpos.push(s.qpos);
        qvel.push(s.qvel);
    }
    (qpos, qvel, terms)
}

#[test]
fn a_minari_dataset_imports_exactly() {
    let import = read_dataset(&fixtures().join("pusher-test-v0")).unwrap();
    assert_eq!(import.dataset_id, "pusher/test-v0");
    assert_eq!(
        import.replayed, 3,
        "no infos/qpos: every state comes from the replay"
    );
    let want = expected("pusher-test-v0");
    assert_eq!(
        import
            .trajectories
            .iter()
            .map(Trajectory::len)
            .collect::<Vec<_>>(),
        [100, 40, 25]
    );
    assert_matches(&import.trajectories, &want, "pusher/test-v0");
    // Episode 0 hit the TimeLimit; 1 and 2 were cut short and force-truncated by Minari.
    assert!(
        import
            .trajectories
            .iter()
            .all(|t| t.truncated && !t.terminated)
    );
    for t in &import.trajectories {
        let names: Vec<&str> = t.reward_terms.keys().map(String::as_str).collect();
        assert_eq!(names, ["reward_ctrl", "reward_dist", "reward_near"]);
    }

    // Humanoid-v5: random actions until it falls, so each episode ends terminated.
    let import = read_dataset(&fixtures().join("humanoid-test-v0")).unwrap();
    assert_eq!(import.replayed, 2);
    assert_matches(
        &import.trajectories,
        &expected("humanoid-test-v0"),
        "humanoid/test-v0",
    );
    assert_eq!(
        import
            .trajectories
            .iter()
            .map(Trajectory::len)
            .collect::<Vec<_>>(),
        [30, 17]
    );
    assert!(
        import
            .trajectories
            .iter()
            .all(|t| t.terminated && !t.truncated)
    );

    // With infos/qpos, infos/qvel the states are read, not replayed: they must still equal a
    // replay in pairlab's env, bit for bit, and so must the reward terms from the infos.
    let import = read_dataset(&fixtures().join("pusher-states-v0")).unwrap();
    assert_eq!(import.replayed, 0);
    assert_matches(
        &import.trajectories,
        &expected("pusher-states-v0"),
        "pusher/states-v0",
    );
    for t in &import.trajectories {
        let (qpos, qvel, terms) = replay(t);
        assert_eq!(bits(&t.qpos), bits(&qpos));
        assert_eq!(bits(&t.qvel), bits(&qvel));
        for (j, name) in ["reward_dist", "reward_ctrl", "reward_near"]
            .iter()
            .enumerate()
        {
            let want: Vec<f64> = terms.iter().map(|r| r[j]).collect();
            assert_eq!(
                bits(&[t.reward_terms[*name].clone()]),
                bits(&[want]),
                "{name}"
            );
        }
    }
}

#[test]
fn the_cli_imports_and_train_bc_learns_from_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pusher.jsonl");
    let ds = fixtures().join("pusher-test-v0");
    let stdout = ok(pairlab(&[
        "import",
        "minari",
        ds.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    assert!(
        stdout.contains("3 episodes of Pusher-v5, 165 steps"),
        "{stdout}"
    );
    let file = read_jsonl(&out).unwrap();
    assert_eq!(file, read_dataset(&ds).unwrap().trajectories);
    assert_matches(&file, &expected("pusher-test-v0"), "pusher/test-v0");
    // `--out <dir>` (the shape) writes trajectories.jsonl inside it.
    let folder = dir.path().join("imported");
    ok(pairlab(&[
        "import",
        "minari",
        ds.to_str().unwrap(),
        "--out",
        folder.to_str().unwrap(),
    ]));
    assert_eq!(
        read_jsonl(&folder.join("trajectories.jsonl")).unwrap(),
        file
    );

    let ckpt = dir.path().join("bc");
    let stdout = ok(pairlab(&[
        "train",
        "bc",
        "--data",
        out.to_str().unwrap(),
        "--out",
        ckpt.to_str().unwrap(),
        "--epochs",
        "1",
        "--batch",
        "8",
        "--window",
        "8",
        "--hidden",
        "16",
    ]));
    let summary: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(summary["episodes"], 3);
    assert_eq!(summary["env_id"], "Pusher-v5");
    assert!(summary["final_train_nll"].as_f64().unwrap().is_finite());
    assert!(ckpt.join("model.safetensors").is_file());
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

/// A damaged copy of a fixture: `damage` gets the copy's folder.
fn damaged(name: &str, damage: impl FnOnce(&Path)) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join(name);
    copy_dir(&fixtures().join(name), &ds);
    damage(&ds);
    (dir, ds)
}

fn h5_rw(ds: &Path) -> hdf5::File {
    hdf5::File::open_rw(ds.join("data/main_data.hdf5")).unwrap()
}

fn edit_metadata(ds: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = ds.join("data/metadata.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&path, v.to_string()).unwrap();
}

fn edit_env_spec(ds: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    edit_metadata(ds, |m| {
        let mut spec: serde_json::Value =
            serde_json::from_str(m["env_spec"].as_str().unwrap()).unwrap();
        edit(&mut spec);
        m["env_spec"] = spec.to_string().into();
    });
}

/// Replaces `group/name` with a new f64 dataset.
fn replace_f64(file: &hdf5::File, group: &str, name: &str, shape: &[usize], values: &[f64]) {
    let g = file.group(group).unwrap();
    g.unlink(name).unwrap();
    g.new_dataset::<f64>()
        .shape(shape)
        .create(name)
        .unwrap()
        .write_raw(values)
        .unwrap();
}

fn read_f64(file: &hdf5::File, path: &str) -> Vec<f64> {
    file.dataset(path).unwrap().read_raw::<f64>().unwrap()
}

/// The import fails with a message containing every piece of `want`, through the library and
/// through the CLI, and the CLI leaves an existing target file as it was, with no temporary.
fn assert_refused(ds: &Path, want: &[&str]) {
    let e = read_dataset(ds).unwrap_err();
    let msg = format!("{:#}", anyhow::Error::from(e));
    eprintln!("refused: {msg}");
    for w in want {
        assert!(msg.contains(w), "{w:?} not in: {msg}");
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.jsonl");
    std::fs::write(&out, "old\n").unwrap();
    let o = pairlab(&[
        "import",
        "minari",
        ds.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    for w in want {
        assert!(stderr.contains(w), "{w:?} not in: {stderr}");
    }
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "old\n");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

#[test]
fn damaged_datasets_are_refused_naming_file_episode_and_problem() {
    let name = "pusher-test-v0";
    let meta = "pusher-test-v0/data/metadata.json";
    let h5 = "pusher-test-v0/data/main_data.hdf5";

    let (_d, ds) = damaged(name, |ds| {
        edit_env_spec(ds, |s| s["id"] = "Hopper-v5".into())
    });
    assert_refused(
        &ds,
        &[meta, "\"Hopper-v5\" is not an env pairlab implements"],
    );

    let (_d, ds) = damaged(name, |ds| {
        edit_env_spec(ds, |s| {
            s["kwargs"] = serde_json::json!({"reward_near_weight": 1.0})
        })
    });
    assert_refused(&ds, &[meta, "reward_near_weight", "Gymnasium's defaults"]);

    let (_d, ds) = damaged(name, |ds| {
        edit_metadata(ds, |m| {
            let s = m["observation_space"]
                .as_str()
                .unwrap()
                .replace("[23]", "[24]");
            m["observation_space"] = s.into();
        })
    });
    assert_refused(
        &ds,
        &[meta, "observation_space is Box float64 [24]", "[23]"],
    );

    let (_d, ds) = damaged(name, |ds| {
        edit_metadata(ds, |m| m["total_episodes"] = 4.into())
    });
    assert_refused(&ds, &[h5, "3 episode groups", "total_episodes 4"]);

    // Found only after every episode was read (and, by the CLI, written to the temporary file).
    let (_d, ds) = damaged(name, |ds| {
        edit_metadata(ds, |m| m["total_steps"] = 999.into())
    });
    assert_refused(
        &ds,
        &[
            h5,
            "episodes hold 165 steps, metadata.json says total_steps 999",
        ],
    );

    // Actions of the wrong width.
    let (_d, ds) = damaged(name, |ds| {
        let f = h5_rw(ds);
        let g = f.group("episode_1").unwrap();
        g.unlink("actions").unwrap();
        g.new_dataset::<f32>()
            .shape([40, 6])
            .create("actions")
            .unwrap()
            .write_raw(&vec![0.0f32; 240])
            .unwrap();
    });
    assert_refused(
        &ds,
        &[
            h5,
            "episode_1",
            "actions has shape [40, 6], expected [40, 7] for Pusher-v5",
        ],
    );

    // Rewards one short of the episode's steps.
    let (_d, ds) = damaged(name, |ds| {
        let f = h5_rw(ds);
        let r = read_f64(&f, "episode_2/rewards");
        replace_f64(&f, "episode_2", "rewards", &[24], &r[..24]);
    });
    assert_refused(
        &ds,
        &[h5, "episode_2", "rewards has shape [24], expected [25]"],
    );

    // A missing dataset.
    let (_d, ds) = damaged(name, |ds| {
        h5_rw(ds)
            .group("episode_2")
            .unwrap()
            .unlink("truncations")
            .unwrap();
    });
    assert_refused(&ds, &[h5, "episode_2", "no dataset truncations"]);

    // A missing episode group.
    let (_d, ds) = damaged(name, |ds| h5_rw(ds).unlink("episode_1").unwrap());
    assert_refused(&ds, &[h5, "2 episode groups", "total_episodes 3"]);

    // NaN in the observations.
    let (_d, ds) = damaged(name, |ds| {
        let f = h5_rw(ds);
        let mut o = read_f64(&f, "episode_0/observations");
        o[5 * 23 + 3] = f64::NAN;
        f.dataset("episode_0/observations")
            .unwrap()
            .write_raw(&o)
            .unwrap();
    });
    assert_refused(&ds, &[h5, "episode_0", "observations[5][3] is NaN"]);

    // An observation off by one ulp: the replay no longer reproduces the data.
    let (_d, ds) = damaged(name, |ds| {
        let f = h5_rw(ds);
        let mut o = read_f64(&f, "episode_1/observations");
        o[10 * 23 + 15] = f64::from_bits(o[10 * 23 + 15].to_bits() + 1);
        f.dataset("episode_1/observations")
            .unwrap()
            .write_raw(&o)
            .unwrap();
    });
    assert_refused(&ds, &[h5, "episode_1", "other observations after step 9"]);

    // An episode that ends before its last row.
    let (_d, ds) = damaged(name, |ds| {
        let f = h5_rw(ds);
        let d = f.dataset("episode_1/truncations").unwrap();
        let mut v = d.read_raw::<bool>().unwrap();
        v[3] = true;
        d.write_raw(&v).unwrap();
    });
    assert_refused(&ds, &[h5, "episode_1", "ends at step 3 of 40"]);

    // A Humanoid episode whose stored end flag disagrees with the env's own termination.
    let (_d, ds) = damaged("humanoid-test-v0", |ds| {
        let f = h5_rw(ds);
        let d = f.dataset("episode_0/terminations").unwrap();
        let mut v = d.read_raw::<bool>().unwrap();
        v[29] = false;
        d.write_raw(&v).unwrap();
    });
    assert_refused(
        &ds,
        &[
            "humanoid-test-v0/data/main_data.hdf5",
            "episode_0",
            "terminations[29] is false, but Humanoid-v5 says terminated = true",
        ],
    );

    // A truncated file, and no file at all.
    let (_d, ds) = damaged(name, |ds| {
        let p = ds.join("data/main_data.hdf5");
        let len = std::fs::metadata(&p).unwrap().len();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&p)
            .unwrap()
            .set_len(len / 2)
            .unwrap();
    });
    assert_refused(&ds, &[h5]);
    let (_d, ds) = damaged(name, |ds| {
        std::fs::remove_file(ds.join("data/main_data.hdf5")).unwrap()
    });
    assert_refused(&ds, &[h5]);
    assert!(matches!(
        read_dataset(&ds).unwrap_err(),
        MinariError::Hdf5 { .. }
    ));
}
