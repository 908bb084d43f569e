//! Policies and behaviour cloning end to end: a teacher network's deterministic rollouts,
//! cloned by `train_bc`, give back the teacher's actions; the CLI's checkpoint paths.

use crate::common::{ok, pairlab};
use serde_json::json;
use std::ops::ControlFlow;
use std::path::Path;

use pairlab::data::trajectory::read_jsonl;
use pairlab::learn::bc::{BcConfig, train_bc};
use pairlab::policy::GaussianMlp;
use pairlab::sim::rng::NpRandom;
use pairlab::sim::{EnvId, EnvSpec};

fn rollout(policy: &Path, out: &Path, episodes: usize, seed: u64, extra: &[&str]) {
    let mut args = vec![
        "rollout",
        "--env",
        "Pusher-v5",
        "--policy",
        policy.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    let (e, s) = (episodes.to_string(), seed.to_string());
    args.extend(["--episodes", &e, "--seed", &s]);
    args.extend(extra);
    ok(pairlab(&args));
}

#[test]
fn behaviour_cloning_recovers_a_teacher_policy() {
    let dir = tempfile::tempdir().unwrap();
    let teacher_dir = dir.path().join("teacher");
    let teacher = GaussianMlp::new(EnvSpec::new(EnvId::PusherV5), &[16], -1.0, 11).unwrap();
    teacher.save(&teacher_dir).unwrap();
    let demos = dir.path().join("demos.jsonl");
    rollout(&teacher_dir, &demos, 24, 0, &["--deterministic"]);
    let held_out = dir.path().join("held_out.jsonl");
    rollout(&teacher_dir, &held_out, 4, 1000, &["--deterministic"]);

    let demos = read_jsonl(&demos).unwrap();
    assert!(
        demos
            .iter()
            .all(|t| t.temperature == Some(0.0) && t.policy_seed.is_none())
    );
    let config = BcConfig {
        epochs: 80,
        hidden: vec![64, 64],
        lr: 3e-3,
        ..BcConfig::default()
    };
    let mut nlls = Vec::new();
    let (student, history) = train_bc(&demos, &config, |e| {
        nlls.push(e.train_nll);
        ControlFlow::Continue(())
    })
    .unwrap();
    assert_eq!(history.len(), 80);
    assert!(
        nlls.windows(2).all(|w| w[1] < w[0]),
        "NLL did not fall every epoch: {nlls:?}"
    );
    assert!(
        history.last().unwrap().val_nll.unwrap() < nlls[0],
        "validation NLL did not fall"
    );

    // On states the student never saw, it acts like the teacher.
    let mut rng = NpRandom::from_seed(0);
    let (mut err, mut scale, mut n) = (0.0, 0.0, 0);
    for t in read_jsonl(&held_out).unwrap() {
        for o in &t.observations {
            let a = teacher.act(o, 1.0, true, &mut rng).unwrap();
            let b = student
                .act(o, &mut Vec::new(), 1.0, true, &mut rng)
                .unwrap();
            for (x, y) in a.iter().zip(&b) {
                err += (x - y).abs() as f64;
                scale += x.abs() as f64;
                n += 1;
            }
        }
    }
    let (err, scale) = (err / n as f64, scale / n as f64);
    eprintln!("student vs teacher: mean |diff| {err:.4}, mean |teacher action| {scale:.4}");
    assert!(
        err < 0.15 * scale,
        "mean |diff| {err} vs action scale {scale}"
    );
}

#[test]
fn train_eval_and_rollout_from_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let zero = dir.path().join("zero.jsonl");
    ok(pairlab(&[
        "rollout",
        "--env",
        "Pusher-v5",
        "--policy",
        "zero",
        "--episodes",
        "12",
        "--out",
        zero.to_str().unwrap(),
    ]));
    let ckpt = dir.path().join("bc");
    let out = ok(pairlab(&[
        "train",
        "bc",
        "--data",
        zero.to_str().unwrap(),
        "--out",
        ckpt.to_str().unwrap(),
        "--epochs",
        "3",
        "--hidden",
        "32,32",
    ]));
    let summary: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(summary["epochs"], 3);
    assert!(ckpt.join("model.safetensors").exists() && ckpt.join("config.json").exists());

    // Evaluation: JSON with the documented fields, identical for 1 and 2 threads.
    let eval = |threads: &str| -> serde_json::Value {
        let out = ok(pairlab(&[
            "eval",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--episodes",
            "6",
            "--seed",
            "3",
            "--json",
            "--threads",
            threads,
            "--sampled",
            "--temperature",
            "1.25",
        ]));
        serde_json::from_str(out.trim()).unwrap()
    };
    let (a, b) = (eval("1"), eval("2"));
    for k in [
        "mean_return",
        "std_return",
        "ci95",
        "episodes",
        "mean_length",
        "time_limit_share",
    ] {
        assert!(a.get(k).is_some(), "no {k}");
        assert_eq!(a[k], b[k], "{k} depends on the thread count");
    }
    assert_eq!(a["episodes"], 6);

    // Sampled rollouts record their temperature and noise seed, and repeat exactly.
    let r1 = dir.path().join("r1.jsonl");
    let r2 = dir.path().join("r2.jsonl");
    rollout(
        &ckpt,
        &r1,
        3,
        5,
        &["--temperature", "1.25", "--threads", "1"],
    );
    rollout(
        &ckpt,
        &r2,
        3,
        5,
        &["--temperature", "1.25", "--threads", "2"],
    );
    assert_eq!(std::fs::read(&r1).unwrap(), std::fs::read(&r2).unwrap());
    let t = &read_jsonl(&r1).unwrap()[0];
    assert_eq!(t.temperature, Some(1.25));
    assert!(t.policy_seed.is_some());

    // Wrong env, missing checkpoint, bad temperature: clear errors.
    let o = pairlab(&[
        "rollout",
        "--env",
        "Humanoid-v5",
        "--policy",
        ckpt.to_str().unwrap(),
        "--out",
        r1.to_str().unwrap(),
    ]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("was trained for Pusher-v5"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = pairlab(&["eval", "--checkpoint", "/nonexistent-ckpt", "--json"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent-ckpt/config.json"));
    let o = pairlab(&[
        "rollout",
        "--env",
        "Pusher-v5",
        "--policy",
        ckpt.to_str().unwrap(),
        "--temperature=-1",
        "--out",
        r1.to_str().unwrap(),
    ]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--temperature must be"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = pairlab(&[
        "train",
        "bc",
        "--data",
        zero.to_str().unwrap(),
        "--out",
        ckpt.to_str().unwrap(),
        "--lr",
        "0",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("lr must be > 0"));
}

/// The architectures a DPO base can have.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Arch {
    Mlp,
    Gru,
}

/// DPO of a Pusher base of `arch` on synthetic labels of its own sampled pairs: every variant
/// lowers the loss and raises the mean chosen-minus-rejected log-likelihood margin of whole
/// trajectories (`trajectory_log_prob`, a GRU from reset through the episode); the command line
/// writes a checkpoint of the same architecture with its metrics. The MLP base is cloned by
/// `train bc` from random episodes (`rnd.jsonl`); the GRU base is a fresh network. The base is
/// left at `base`, its labels at `prefs.jsonl`, in the returned directory.
fn dpo_raises_the_margin(arch: Arch) -> tempfile::TempDir {
    use pairlab::data::prefs::load_pairs;
    use pairlab::learn::dpo::{DpoConfig, Variant, train_dpo, trajectory_log_prob};
    use pairlab::policy::Policy;
    use pairlab::policy::gru::GaussianGru;
    let dir = tempfile::tempdir().unwrap();
    let p = |s: &str| dir.path().join(s);
    let n_pairs = match arch {
        Arch::Mlp => {
            ok(pairlab(&[
                "rollout",
                "--env",
                "Pusher-v5",
                "--episodes",
                "20",
                "--out",
                p("rnd.jsonl").to_str().unwrap(),
            ]));
            ok(pairlab(&[
                "train",
                "bc",
                "--data",
                p("rnd.jsonl").to_str().unwrap(),
                "--out",
                p("base").to_str().unwrap(),
                "--epochs",
                "3",
                "--hidden",
                "32,32",
            ]));
            12
        }
        Arch::Gru => {
            let base = GaussianGru::new(EnvSpec::new(EnvId::PusherV5), 16, -0.5, 5).unwrap();
            base.save(&p("base")).unwrap();
            8
        }
    };
    rollout(
        &p("base"),
        &p("pairs.jsonl"),
        2 * n_pairs,
        50,
        &["--group", "2", "--temperature", "1.0", "--whole-episode"],
    );
    let out = ok(pairlab(&[
        "label",
        "synthetic",
        "--trajectories",
        p("pairs.jsonl").to_str().unwrap(),
        "--out",
        p("prefs.jsonl").to_str().unwrap(),
    ]));
    assert!(out.contains(&format!("{n_pairs} pairs")), "{out}");
    let pairs = load_pairs(&p("prefs.jsonl")).unwrap();
    assert_eq!(pairs.len(), n_pairs);
    for pair in &pairs {
        assert!(
            pair.chosen.episode_return() >= pair.rejected.episode_return(),
            "higher return wins"
        );
        assert_eq!(pair.chosen.qpos0, pair.rejected.qpos0, "same start state");
    }
    let base = Policy::load(&p("base")).unwrap();
    let margin = |net: &Policy| -> f64 {
        pairs
            .iter()
            .map(|x| {
                trajectory_log_prob(net, &x.chosen).unwrap()
                    - trajectory_log_prob(net, &x.rejected).unwrap()
            })
            .sum::<f64>()
            / pairs.len() as f64
    };
    let same_arch = |net: &Policy| {
        matches!(
            (arch, net),
            (Arch::Mlp, Policy::Mlp(_)) | (Arch::Gru, Policy::Gru(_))
        )
    };
    for variant in [Variant::RefFree, Variant::Ref, Variant::Regularized] {
        let paper = DpoConfig::paper();
        let c = DpoConfig {
            variant,
            lr: if arch == Arch::Gru { 3e-3 } else { 1e-3 },
            epochs: 3,
            batch: if arch == Arch::Gru { 2 } else { paper.batch },
            val_frac: 0.0,
            eval_episodes: 0,
            lambda: 0.1,
            ..paper
        };
        let threads = if arch == Arch::Gru { 1 } else { 2 };
        let (net, history, best) = train_dpo(&p("base"), &pairs, &c, Some(threads), |_| {
            ControlFlow::Continue(())
        })
        .unwrap();
        assert!(same_arch(&net), "a {arch:?} base gives a {arch:?}");
        // Epoch 0 (the base, before any step) comes first; with no evaluation the last
        // epoch is kept.
        assert_eq!((history.len(), best), (4, 3), "epochs 0..=3, the last kept");
        assert_eq!(history[0].epoch, 0);
        assert!(
            history[3].train_loss < history[0].train_loss,
            "{arch:?} {variant:?}: loss did not fall: {:?}",
            history.iter().map(|h| h.train_loss).collect::<Vec<_>>()
        );
        let (m0, m1) = (margin(&base), margin(&net));
        eprintln!("{arch:?} {variant:?}: margin {m0:.2} -> {m1:.2}");
        assert!(m1 > m0 + 1.0, "{arch:?} {variant:?}: margin {m0} -> {m1}");
    }

    // The command line: the kept checkpoint, of the base's architecture, and its metrics.
    let (epochs, eval_episodes) = match arch {
        Arch::Mlp => (2, "3"),
        Arch::Gru => (1, "2"),
    };
    let epochs_arg = epochs.to_string();
    let mut args = vec![
        "train",
        "dpo",
        "--prefs",
        p("prefs.jsonl").to_str().unwrap(),
        "--base",
        p("base").to_str().unwrap(),
        "--out",
        p("dpo").to_str().unwrap(),
        "--epochs",
        &epochs_arg,
        "--eval-episodes",
        eval_episodes,
        "--lr",
        "1e-4",
    ]
    .into_iter()
    .map(String::from)
    .collect::<Vec<_>>();
    if arch == Arch::Mlp {
        args.extend(["--variant".into(), "regularized".into()]);
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = ok(pairlab(&args));
    let s: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert!(s["best_eval_return"].as_f64().is_some(), "{s}");
    let tuned = Policy::load(&p("dpo")).unwrap();
    assert!(same_arch(&tuned), "the CLI keeps the architecture");
    assert_eq!(tuned.config().provenance["trained_by"], "pairlab train dpo");
    let metrics: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(p("dpo/metrics.json")).unwrap()).unwrap();
    assert_eq!(metrics.len(), epochs + 1, "epochs 0 to {epochs}");
    dir
}

#[test]
fn dpo_on_synthetic_labels_raises_the_chosen_rejected_margin() {
    let dir = dpo_raises_the_margin(Arch::Mlp);
    let p = |s: &str| dir.path().join(s);
    // Errors that name the problem.
    let o = pairlab(&[
        "train",
        "dpo",
        "--prefs",
        p("prefs.jsonl").to_str().unwrap(),
        "--base",
        p("base").to_str().unwrap(),
        "--out",
        p("x").to_str().unwrap(),
        "--variant",
        "sft",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown DPO variant \"sft\""));
    // Pairs that do not share a start state are refused.
    let o = pairlab(&[
        "label",
        "synthetic",
        "--trajectories",
        p("rnd.jsonl").to_str().unwrap(),
        "--out",
        p("bad.jsonl").to_str().unwrap(),
    ]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("do not start from the same state"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::write(p("broken.jsonl"), "{\"pair_id\": \"a\"}\n").unwrap();
    let o = pairlab(&[
        "train",
        "dpo",
        "--prefs",
        p("broken.jsonl").to_str().unwrap(),
        "--base",
        p("base").to_str().unwrap(),
        "--out",
        p("x").to_str().unwrap(),
    ]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("line 1: not a preference record"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn ppo_solves_cartpole_and_its_pusher_actor_is_a_policy_checkpoint() {
    use pairlab::learn::ppo::{PpoConfig, train_ppo};
    let c = PpoConfig {
        steps: 100_000,
        seed: 0,
        ..PpoConfig::default()
    };
    let r = train_ppo(EnvSpec::new(EnvId::CartPoleV1), &c, |_| {
        ControlFlow::Continue(())
    })
    .unwrap();
    assert!(
        r.policy.config().is_categorical(),
        "a Discrete space gives a categorical actor"
    );
    let returns = r.evaluate(20, 1_000_000).unwrap();
    let mean = returns.iter().sum::<f64>() / 20.0;
    eprintln!("CartPole PPO, 100k steps: deterministic eval mean {mean}");
    assert!(mean >= 475.0, "eval mean {mean}");
    let curve: Vec<f64> = r
        .history
        .iter()
        .filter_map(|u| u.mean_episode_return)
        .collect();
    assert!(
        curve.last().unwrap() > &(curve[0] * 5.0),
        "no learning curve: {curve:?}"
    );

    // Box actions: a short run on Pusher gives a tanh Gaussian-MLP checkpoint that the rest of
    // pairlab (rollout, eval, DPO) loads.
    let c = PpoConfig {
        steps: 4096,
        n_envs: 2,
        n_steps: 1024,
        epochs: 2,
        ..PpoConfig::default()
    };
    let r = train_ppo(EnvSpec::new(EnvId::PusherV5), &c, |_| {
        ControlFlow::Continue(())
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let pairlab::policy::AnyPolicy::Gaussian(pairlab::policy::Policy::Mlp(policy)) = &r.policy
    else {
        panic!("a Box space gives a Gaussian MLP actor")
    };
    policy.save(dir.path()).unwrap();
    let back = GaussianMlp::load(dir.path()).unwrap();
    let obs = vec![0.1; 23];
    let mut rng = NpRandom::from_seed(0);
    assert_eq!(
        policy.act(&obs, 1.0, true, &mut rng).unwrap(),
        back.act(&obs, 1.0, true, &mut rng).unwrap()
    );
    let greedy = r.evaluate(2, 5).unwrap();
    assert_eq!(greedy.len(), 2);
}

#[test]
fn behaviour_cloning_of_a_gru_teacher_carries_the_hidden_state() {
    use pairlab::learn::bc::BcArch;
    use pairlab::policy::Policy;
    use pairlab::policy::gru::GaussianGru;
    let dir = tempfile::tempdir().unwrap();
    let teacher_dir = dir.path().join("teacher");
    let teacher = GaussianGru::new(EnvSpec::new(EnvId::PusherV5), 16, -1.0, 21).unwrap();
    teacher.save(&teacher_dir).unwrap();
    let demos = dir.path().join("demos.jsonl");
    rollout(&teacher_dir, &demos, 16, 0, &["--deterministic"]);
    let held_out = dir.path().join("held_out.jsonl");
    rollout(&teacher_dir, &held_out, 2, 777, &["--deterministic"]);
    // Windows as long as the episodes: the student sees the whole history, as the teacher did.
    let config = BcConfig {
        arch: BcArch::Gru,
        gru_hidden: 32,
        window: 100,
        batch: 8,
        epochs: 60,
        lr: 1e-2,
        ..BcConfig::default()
    };
    let (student, history) = train_bc(&read_jsonl(&demos).unwrap(), &config, |_| {
        ControlFlow::Continue(())
    })
    .unwrap();
    assert!(matches!(student, Policy::Gru(_)));
    assert!(history.last().unwrap().train_nll < history[0].train_nll - 1.0);
    let teacher = Policy::Gru(teacher);
    let mut rng = NpRandom::from_seed(0);
    let (mut err, mut scale, mut n) = (0.0, 0.0, 0);
    for t in read_jsonl(&held_out).unwrap() {
        let (mut ht, mut hs) = (teacher.initial_state(), student.initial_state());
        for o in &t.observations[..t.len()] {
            let a = teacher.act(o, &mut ht, 1.0, true, &mut rng).unwrap();
            let b = student.act(o, &mut hs, 1.0, true, &mut rng).unwrap();
            for (x, y) in a.iter().zip(&b) {
                err += (x - y).abs() as f64;
                scale += x.abs() as f64;
                n += 1;
            }
        }
    }
    let (err, scale) = (err / n as f64, scale / n as f64);
    eprintln!("GRU student vs teacher: mean |diff| {err:.4}, mean |teacher action| {scale:.4}");
    assert!(
        err < 0.3 * scale,
        "mean |diff| {err} vs action scale {scale}"
    );
    // The checkpoint round-trips through the CLI's loaders (rollout and eval take it).
    let ckpt = dir.path().join("student");
    student.save(&ckpt).unwrap();
    let out = ok(pairlab(&[
        "eval",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--episodes",
        "2",
        "--json",
    ]));
    assert!(out.contains("mean_return"));
}

#[test]
fn dpo_of_a_gru_base_raises_the_margin_over_whole_trajectories() {
    dpo_raises_the_margin(Arch::Gru);
}

/// The shipped BC base, from the repository root.
fn shipped_base() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/pusher-bc")
}

#[test]
fn branch_pairs_share_their_prefix_and_differ_only_from_the_noise_window() {
    let dir = tempfile::tempdir().unwrap();
    let (pairs, det) = (dir.path().join("b.jsonl"), dir.path().join("d.jsonl"));
    let base = shipped_base();
    rollout(
        &base,
        &pairs,
        8,
        70,
        &["--group", "2", "--temperature", "1.25", "--branch", "10"],
    );
    rollout(&base, &det, 4, 70, &["--deterministic"]);
    let (b, d) = (read_jsonl(&pairs).unwrap(), read_jsonl(&det).unwrap());
    let acts = |t: &pairlab::data::trajectory::Trajectory| match &t.actions {
        pairlab::data::trajectory::Actions::Box(a) => a.clone(),
        _ => panic!("Pusher has Box actions"),
    };
    for (k, pair) in b.chunks(2).enumerate() {
        let [s, e] = pair[0]
            .noise_window
            .expect("a branch pair records its window");
        assert_eq!(pair[1].noise_window, Some([s, e]), "one window per pair");
        assert_eq!(e - s, 10);
        let (x, y, m) = (acts(&pair[0]), acts(&pair[1]), acts(&d[k]));
        // Before the window both are the deterministic policy's own episode, bit for bit.
        assert_eq!(x[..s], m[..s]);
        assert_eq!(y[..s], m[..s]);
        // In the window they sample, and differently.
        assert_ne!(x[s], y[s]);
        assert_ne!(x[s], m[s]);
        // The noise's own control cost is recorded: 0.1 * |a - mean|^2 summed over the window
        // (at the window's first step the state is the deterministic one's, so its mean is m[s]).
        let first: f64 = x[s]
            .iter()
            .zip(&m[s])
            .map(|(a, b)| 0.1 * ((a - b) as f64).powi(2))
            .sum();
        let cost = pair[0].noise_cost.unwrap();
        assert!(cost >= first && cost > 0.0, "{cost} vs {first}");
    }
    // Bad windows are refused with the reason.
    let o = pairlab(&[
        "rollout",
        "--env",
        "Pusher-v5",
        "--policy",
        base.to_str().unwrap(),
        "--branch",
        "101",
        "--out",
        dir.path().join("x.jsonl").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--branch 101"), "{err}");
}

#[test]
fn a_branch_drawn_past_a_fall_is_drawn_again_within_the_episode() {
    // An untrained Humanoid falls within a few dozen steps, so most first draws of the start
    // (uniform over 0..=999) land past the end of the deterministic episode.
    let dir = tempfile::tempdir().unwrap();
    let net_dir = crate::common::untrained_humanoid(dir.path());
    let (pairs, det) = (dir.path().join("b.jsonl"), dir.path().join("d.jsonl"));
    let run = |out: &Path, episodes: &str, extra: &[&str]| {
        let mut args = vec![
            "rollout",
            "--env",
            "Humanoid-v5",
            "--policy",
            net_dir.to_str().unwrap(),
            "--episodes",
            episodes,
            "--seed",
            "40",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(extra);
        ok(pairlab(&args));
    };
    run(&pairs, "12", &["--group", "2", "--temperature", "1.0"]);
    run(&det, "6", &["--deterministic"]);
    let (b, d) = (read_jsonl(&pairs).unwrap(), read_jsonl(&det).unwrap());
    let acts = |t: &pairlab::data::trajectory::Trajectory| match &t.actions {
        pairlab::data::trajectory::Actions::Box(a) => a.clone(),
        _ => panic!("Humanoid has Box actions"),
    };
    let mut redrawn = 0;
    for (k, pair) in b.chunks(2).enumerate() {
        let m = acts(&d[k]);
        let len = m.len();
        let [s, e] = pair[0]
            .noise_window
            .expect("a branch pair records its window");
        assert_eq!(pair[1].noise_window, Some([s, e]), "one window per pair");
        let first = pairlab::rollout::branch_window(40 + k as u64, 1, 1000);
        if first[0] < len {
            assert_eq!(
                [s, e],
                first,
                "pair {k}: a start the episode reaches is kept"
            );
        } else {
            redrawn += 1;
            assert_eq!(
                [s, e],
                pairlab::rollout::branch_redraw(40 + k as u64, 1, len)
            );
        }
        // Every pair samples inside its episode: the two differ from the window on, and share
        // the deterministic prefix before it.
        assert!(
            s < len,
            "pair {k}: start {s}, deterministic episode of {len} steps"
        );
        let (x, y) = (acts(&pair[0]), acts(&pair[1]));
        assert_eq!(x[..s], m[..s]);
        assert_eq!(y[..s], m[..s]);
        assert_ne!(x[s], y[s], "pair {k}");
    }
    assert!(
        redrawn > 0,
        "no first draw fell past a fall: the test checks nothing"
    );
}

#[test]
fn branch_before_end_puts_every_window_in_the_last_steps_before_the_fall() {
    // An untrained Humanoid falls within a few dozen steps from every start, so every pair's
    // window must end within the last K steps of its deterministic episode.
    let dir = tempfile::tempdir().unwrap();
    let net_dir = crate::common::untrained_humanoid(dir.path());
    let (pairs, det) = (dir.path().join("b.jsonl"), dir.path().join("d.jsonl"));
    let net = net_dir.to_str().unwrap();
    let base = [
        "rollout",
        "--env",
        "Humanoid-v5",
        "--policy",
        net,
        "--seed",
        "70",
    ];
    fn join<'a>(a: &[&'a str], b: &[&'a str]) -> Vec<&'a str> {
        [a, b].concat()
    }
    let with = |extra: &[&str]| pairlab(&join(&base, extra));
    ok(with(&[
        "--episodes",
        "12",
        "--group",
        "2",
        "--temperature",
        "1.0",
        "--branch",
        "3",
        "--branch-before-end",
        "10",
        "--out",
        pairs.to_str().unwrap(),
    ]));
    ok(with(&[
        "--episodes",
        "6",
        "--deterministic",
        "--out",
        det.to_str().unwrap(),
    ]));
    let (b, d) = (read_jsonl(&pairs).unwrap(), read_jsonl(&det).unwrap());
    for (k, pair) in b.chunks(2).enumerate() {
        assert!(
            d[k].terminated,
            "pair {k}: the untrained policy did not fall"
        );
        let len = d[k].len();
        let w = pair[0]
            .noise_window
            .expect("a branch pair records its window");
        assert_eq!(pair[1].noise_window, Some(w));
        assert_eq!(
            w,
            pairlab::rollout::branch_before_end(70 + k as u64, 3, 10, len)
        );
        assert!(
            w[1] <= len && w[0] + 10 >= len,
            "pair {k}: window {w:?}, fall after {len} steps"
        );
        assert_ne!(
            pair[0].observations, pair[1].observations,
            "pair {k}: the noise made no difference"
        );
    }
    // It places a branch window, so it needs one.
    let out = with(&[
        "--episodes",
        "2",
        "--branch-before-end",
        "10",
        "--out",
        pairs.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--branch-before-end"), "{err}");
}

#[test]
fn eval_against_a_base_reports_the_paired_difference_on_the_same_seeds() {
    let base = shipped_base();
    let b = base.to_str().unwrap();
    let out = ok(pairlab(&[
        "eval",
        "--checkpoint",
        b,
        "--against",
        b,
        "--episodes",
        "30",
        "--seed",
        "500",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let returns = v["returns"].as_array().unwrap();
    assert_eq!(returns.len(), 30);
    let mean: f64 = returns.iter().map(|r| r.as_f64().unwrap()).sum::<f64>() / 30.0;
    assert!((mean - v["mean_return"].as_f64().unwrap()).abs() < 1e-9);
    // A policy against itself: no difference, no spread, half the seeds "won".
    assert_eq!(v["paired"]["mean_diff"].as_f64(), Some(0.0));
    assert_eq!(v["paired"]["ci95"].as_f64(), Some(0.0));
    assert_eq!(v["paired"]["win_rate"].as_f64(), Some(0.5));
    assert_eq!(v["against"]["returns"], v["returns"]);
    // Episode i is seed 500 + i: one episode from seed 503 is returns[3].
    let one = ok(pairlab(&[
        "eval",
        "--checkpoint",
        b,
        "--episodes",
        "1",
        "--seed",
        "503",
        "--json",
    ]));
    let one: serde_json::Value = serde_json::from_str(one.trim()).unwrap();
    assert_eq!(one["returns"][0], returns[3]);
}

#[test]
fn dpo_whose_every_epoch_is_worse_keeps_the_base() {
    // Labels turned around (the lower return "wins"), a large learning rate: every epoch makes
    // the policy worse on the selection seeds, so the kept epoch is 0 and the checkpoint acts
    // exactly as the base.
    let dir = tempfile::tempdir().unwrap();
    let p = |s: &str| dir.path().join(s);
    let base = shipped_base();
    rollout(
        &base,
        &p("pairs.jsonl"),
        60,
        30_000,
        &["--group", "2", "--temperature", "1.25", "--whole-episode"],
    );
    ok(pairlab(&[
        "label",
        "synthetic",
        "--trajectories",
        p("pairs.jsonl").to_str().unwrap(),
        "--out",
        p("prefs.jsonl").to_str().unwrap(),
    ]));
    let flipped: String = std::fs::read_to_string(p("prefs.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let c = v["chosen"].take();
            v["chosen"] = v["rejected"].take();
            v["rejected"] = c;
            v.to_string() + "\n"
        })
        .collect();
    std::fs::write(p("flipped.jsonl"), flipped).unwrap();
    let out = ok(pairlab(&[
        "train",
        "dpo",
        "--prefs",
        p("flipped.jsonl").to_str().unwrap(),
        "--base",
        base.to_str().unwrap(),
        "--out",
        p("dpo").to_str().unwrap(),
        "--paper",
        "--lr",
        "3e-3",
        "--epochs",
        "3",
        "--eval-episodes",
        "20",
    ]));
    let s: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(s["best_epoch"], 0, "{s}");
    assert_eq!(s["best_eval_return"], s["base_eval_return"], "{s}");
    // --paper's preset, with the flags given beside it on top.
    let c = &s["config"];
    assert_eq!(
        (
            &c["variant"],
            &c["lr"],
            &c["epochs"],
            &c["batch"],
            &c["length_norm"],
            &c["beta"]
        ),
        (
            &json!("ref-free"),
            &json!(3e-3),
            &json!(3),
            &json!(1),
            &json!(false),
            &json!(0.3)
        ),
        "{s}"
    );
    let metrics: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(p("dpo/metrics.json")).unwrap()).unwrap();
    let at = |e: usize| metrics[e]["eval"]["mean_return"].as_f64().unwrap();
    for e in 1..=3 {
        assert!(at(e) < at(0), "epoch {e}: {} vs base {}", at(e), at(0));
    }
    let eval = |c: &Path| -> serde_json::Value {
        let o = ok(pairlab(&[
            "eval",
            "--checkpoint",
            c.to_str().unwrap(),
            "--episodes",
            "10",
            "--json",
        ]));
        serde_json::from_str::<serde_json::Value>(o.trim()).unwrap()["returns"].clone()
    };
    assert_eq!(eval(&p("dpo")), eval(&base));
}

/// Checkpoints written before policies were built over a `VarMap` (the shipped BC base, and a
/// GRU that `train bc --arch gru` wrote then) load, act exactly as they did then (a
/// deterministic episode recorded then with `pairlab rollout`), and save back byte for byte.
#[test]
fn old_checkpoints_act_as_recorded_and_save_back_byte_identically() {
    use pairlab::policy::Policy;
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/policy");
    for (ckpt, episode) in [
        (shipped_base(), fixtures.join("pusher-bc-episode.jsonl")),
        (
            fixtures.join("pusher-gru"),
            fixtures.join("pusher-gru-episode.jsonl"),
        ),
    ] {
        let policy = Policy::load(&ckpt).unwrap();
        let dir = tempfile::tempdir().unwrap();
        policy.save(dir.path()).unwrap();
        for f in ["model.safetensors", "config.json"] {
            let (a, b) = (
                std::fs::read(ckpt.join(f)).unwrap(),
                std::fs::read(dir.path().join(f)).unwrap(),
            );
            assert!(
                a == b,
                "{}: {f} is not written back as it was",
                ckpt.display()
            );
        }
        let back = Policy::load(dir.path()).unwrap();
        let recorded = &read_jsonl(&episode).unwrap()[0];
        let pairlab::data::trajectory::Actions::Box(actions) = &recorded.actions else {
            panic!("Pusher has Box actions")
        };
        let mut rng = NpRandom::from_seed(0);
        let (mut h, mut h_back) = (policy.initial_state(), back.initial_state());
        for (k, (o, a)) in recorded.observations.iter().zip(actions).enumerate() {
            let before = h.clone();
            let now = policy.act(o, &mut h, 1.0, true, &mut rng).unwrap();
            // As recorded up to float rounding: candle's matmul (gemm) picks its blocking by
            // the CPU's caches, so another machine may round the last bit differently (seen:
            // 0.42718792 here for 0.4271879 recorded elsewhere).
            let off = now
                .iter()
                .zip(a)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(
                now.len() == a.len() && off < 1e-5,
                "{}: step {k}: {now:?} against {a:?}",
                ckpt.display()
            );
            // (The hidden state advances with the observation alone, sampled or not.)
            let seed = k as u64;
            assert_eq!(
                policy
                    .act(
                        o,
                        &mut before.clone(),
                        1.3,
                        false,
                        &mut NpRandom::from_seed(seed)
                    )
                    .unwrap(),
                back.act(o, &mut h_back, 1.3, false, &mut NpRandom::from_seed(seed))
                    .unwrap(),
                "{}: the saved copy samples differently at step {k}",
                ckpt.display()
            );
        }
    }
}

/// The last line of a command's stdout as JSON (the summary `train` commands print).
fn summary(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout.lines().last().expect("a summary line")).unwrap()
}

#[test]
fn a_cartpole_ppo_checkpoint_is_evaluated_rolled_out_and_refused_by_dpo() {
    use pairlab::data::trajectory::Actions;
    use pairlab::policy::CategoricalMlp;
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    let ckpt = p("ppo");
    let s = |x: &Path| x.to_str().unwrap().to_owned();
    // A short run: a policy that balances a little, so returns differ episode to episode.
    let out = ok(pairlab(&[
        "train",
        "ppo",
        "--env",
        "CartPole-v1",
        "--out",
        &s(&ckpt),
        "--steps",
        "6144",
        "--n-steps",
        "1024",
        "--epochs",
        "4",
        "--eval-episodes",
        "8",
    ]));
    let trained = summary(&out);
    assert_eq!(trained["checkpoint"], json!(s(&ckpt)), "{trained}");
    assert_eq!(trained["policy"], "categorical_mlp", "{trained}");
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ckpt.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["arch"], "categorical_mlp");
    assert_eq!(config["format_version"], 2);
    assert_eq!(config["act_dim"], 2);
    assert_eq!(config["provenance"]["trained_by"], "pairlab train ppo");

    // `eval` on the checkpoint, greedy, on the seeds `train ppo` evaluated on: the same
    // returns, episode by episode.
    let eval = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--episodes",
            "8",
            "--seed",
            "1000000",
            "--json",
        ];
        args.extend(extra);
        summary(&ok(pairlab(&args)))
    };
    let greedy = eval(&[]);
    assert_eq!(greedy["deterministic"], true);
    assert_eq!(greedy["env_id"], "CartPole-v1");
    assert_eq!(greedy["returns"], trained["eval_returns"], "{greedy}");
    assert_eq!(greedy["mean_return"], trained["eval_mean_return"]);
    // Sampled: seeded, so the same twice.
    let sampled = eval(&["--sampled"]);
    assert_eq!(sampled["deterministic"], false);
    assert_eq!(sampled["returns"], eval(&["--sampled"])["returns"]);

    // `rollout --policy` on it: valid Discrete trajectories whose sampled actions are the
    // policy's own draws from each episode's recorded seed.
    let traj = p("cart.jsonl");
    ok(pairlab(&[
        "rollout",
        "--env",
        "CartPole-v1",
        "--policy",
        &s(&ckpt),
        "--episodes",
        "4",
        "--seed",
        "7",
        "--out",
        &s(&traj),
    ]));
    let trajs = read_jsonl(&traj).unwrap();
    assert_eq!(trajs.len(), 4);
    let policy = CategoricalMlp::load(&ckpt).unwrap();
    let mut off_argmax = 0;
    for (i, t) in trajs.iter().enumerate() {
        assert_eq!(t.env_id, EnvId::CartPoleV1);
        assert_eq!(t.seed, 7 + i as u64);
        assert_eq!(t.temperature, Some(1.0));
        assert_eq!(t.policy, s(&ckpt));
        let Actions::Discrete(actions) = &t.actions else {
            panic!("CartPole has Discrete actions")
        };
        assert_eq!(actions.len(), t.len());
        let mut rng = NpRandom::from_seed(t.policy_seed.expect("a sampling policy's seed"));
        for (k, (o, a)) in t.observations.iter().zip(actions).enumerate() {
            assert_eq!(
                policy.act(o, 1.0, false, &mut rng).unwrap(),
                *a,
                "episode {i} step {k}"
            );
            off_argmax += (policy.act(o, 1.0, true, &mut rng).unwrap() != *a) as usize;
        }
    }
    assert!(off_argmax > 0, "the sampled rollouts never left the argmax");
    // Deterministic rollouts on the evaluation seeds give the evaluation's returns.
    let det = p("det.jsonl");
    ok(pairlab(&[
        "rollout",
        "--env",
        "CartPole-v1",
        "--policy",
        &s(&ckpt),
        "--episodes",
        "8",
        "--seed",
        "1000000",
        "--deterministic",
        "--out",
        &s(&det),
    ]));
    let returns: Vec<f64> = read_jsonl(&det)
        .unwrap()
        .iter()
        .map(|t| t.episode_return().unwrap())
        .collect();
    assert_eq!(json!(returns), trained["eval_returns"]);
    // Another env: refused by name.
    let o = pairlab(&[
        "rollout",
        "--env",
        "Pusher-v5",
        "--policy",
        &s(&ckpt),
        "--out",
        &s(&p("x.jsonl")),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("trained for CartPole-v1"),
        "{err}"
    );

    // DPO needs a Gaussian base: refused, saying why, before any training.
    let pairs = p("pairs.jsonl");
    ok(pairlab(&[
        "rollout",
        "--env",
        "CartPole-v1",
        "--policy",
        &s(&ckpt),
        "--episodes",
        "4",
        "--group",
        "2",
        "--out",
        &s(&pairs),
    ]));
    let prefs = p("prefs.jsonl");
    ok(pairlab(&[
        "label",
        "synthetic",
        "--trajectories",
        &s(&pairs),
        "--out",
        &s(&prefs),
    ]));
    let o = pairlab(&[
        "train",
        "dpo",
        "--prefs",
        &s(&prefs),
        "--base",
        &s(&ckpt),
        "--out",
        &s(&p("dpo")),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("a categorical policy for CartPole-v1")
            && err.contains("needs a Gaussian policy"),
        "{err}"
    );
    assert!(!p("dpo").exists());
}

#[test]
fn the_shipped_humanoid_policies_load_and_act_as_their_reports_say() {
    for (asset, arch) in [
        ("assets/humanoid-expert", "mlp"),
        ("assets/humanoid-bc", "gru"),
    ] {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join(asset);
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("eval-report.json")).unwrap()).unwrap();
        assert_eq!(report["env_id"], "Humanoid-v5", "{asset}");
        let config: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("config.json")).unwrap()).unwrap();
        assert!(
            config.to_string().to_lowercase().contains(arch),
            "{asset} is not a {arch}"
        );
        // Its first held-out episode, as the report has it (the same binary and MuJoCo give
        // the same bits; another machine's rounding may move a long episode a little).
        let out = ok(pairlab(&[
            "eval",
            "--checkpoint",
            dir.to_str().unwrap(),
            "--episodes",
            "1",
            "--seed",
            "2000000",
            "--json",
        ]));
        let e: serde_json::Value = serde_json::from_str(&out).unwrap();
        let (got, want) = (
            e["returns"][0].as_f64().unwrap(),
            report["returns"][0].as_f64().unwrap(),
        );
        assert!(
            (got - want).abs() < 0.05 * want.abs(),
            "{asset}: {got} against the report's {want}"
        );
    }
}
