//! Branch pairs from snapshots: each episode of a branch group goes on from a snapshot of the
//! group's reference episode (the whole `mjData` and the policy's recurrent state) instead of
//! re-simulating the shared prefix from reset. The output must be what re-simulating gives,
//! bit for bit: every trajectory of both paths, compared as its exact JSON text (f64 written
//! round-trip exact), on the paths that differ most: windows redrawn past a fall, windows
//! before the end, a GRU policy's state, groups of three with a partial last group.

use std::path::{Path, PathBuf};

use pairlab::data::trajectory::Trajectory;
use pairlab::policy::AnyPolicy;
use pairlab::rollout::{PolicyChoice, RolloutConfig, rollout_resimulated, rollout_with};
use pairlab::sim::{EnvId, EnvSpec};

fn both(config: &RolloutConfig, policy: &Path) -> (Vec<String>, Vec<String>, Vec<Trajectory>) {
    let net = AnyPolicy::load(policy).unwrap();
    let mut fast = Vec::new();
    let mut slow = Vec::new();
    let mut trajs = Vec::new();
    rollout_with(config, Some(net.as_policy_ref()), |t| {
        fast.push(serde_json::to_string(t).unwrap());
        trajs.push(t.clone());
        Ok(())
    })
    .unwrap();
    rollout_resimulated(config, Some(net.as_policy_ref()), |t| {
        slow.push(serde_json::to_string(t).unwrap());
        Ok(())
    })
    .unwrap();
    (fast, slow, trajs)
}

fn config(env: EnvId, policy: &Path, episodes: usize, group: usize) -> RolloutConfig {
    RolloutConfig {
        spec: EnvSpec::new(env),
        policy: PolicyChoice::Checkpoint(policy.to_path_buf()),
        episodes,
        seed: 40,
        threads: Some(2),
        temperature: 1.0,
        deterministic: false,
        group,
        branch: Some(1),
        branch_before_end: None,
    }
}

fn same(what: &str, fast: &[String], slow: &[String]) {
    assert_eq!(fast.len(), slow.len(), "{what}");
    for (k, (a, b)) in fast.iter().zip(slow).enumerate() {
        if a != b {
            let (x, y): (serde_json::Value, serde_json::Value) = (
                serde_json::from_str(a).unwrap(),
                serde_json::from_str(b).unwrap(),
            );
            for (key, v) in x.as_object().unwrap() {
                if *v != y[key] {
                    let first = v.as_array().and_then(|xs| {
                        xs.iter()
                            .zip(y[key].as_array().unwrap())
                            .position(|(p, q)| p != q)
                    });
                    eprintln!("{what}: episode {k}: {key} differs, first at {first:?}");
                }
            }
        }
        assert!(a == b, "{what}: episode {k} differs between the two paths");
    }
}

#[test]
fn branch_pairs_from_snapshots_are_the_resimulated_ones_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let humanoid = crate::common::untrained_humanoid(dir.path());
    // An untrained Humanoid falls within a few dozen steps: first draws land past the fall
    // and are drawn again (Pusher, below, never ends early: its first draws are kept).
    let c = config(EnvId::HumanoidV5, &humanoid, 24, 2);
    let (fast, slow, t) = both(&c, &humanoid);
    same("Humanoid, one-step windows", &fast, &slow);
    let redrawn = t
        .chunks(2)
        .enumerate()
        .filter(|(k, p)| {
            p[0].noise_window != Some(pairlab::rollout::branch_window(40 + *k as u64, 1, 1000))
        })
        .count();
    assert!(redrawn > 0, "windows drawn again within the episode");
    // Windows before the end (the reference runs to its fall), 5 steps wide.
    let c = RolloutConfig {
        branch: Some(5),
        branch_before_end: Some(20),
        ..config(EnvId::HumanoidV5, &humanoid, 10, 2)
    };
    let (fast, slow, _) = both(&c, &humanoid);
    same("Humanoid, windows before the fall", &fast, &slow);
    // The shipped Humanoid GRU base, as the failure-pair script runs it: windows within the
    // last 60 steps of episodes hundreds of steps long (restored from a late snapshot).
    let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/humanoid-bc");
    let c = RolloutConfig {
        branch: Some(20),
        branch_before_end: Some(60),
        temperature: 0.33,
        seed: 3_000_000,
        ..config(EnvId::HumanoidV5, &base, 4, 2)
    };
    let (fast, slow, t) = both(&c, &base);
    same("Humanoid GRU base, failure pairs", &fast, &slow);
    assert!(
        t.iter().any(|t| t.noise_window.unwrap()[0] > 100),
        "a window far into the episode"
    );
    // A GRU policy (its recurrent state is part of the snapshot), groups of three, seven
    // episodes (the last group partial), ten-step windows over Pusher's 100 steps.
    let gru: PathBuf =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/policy/pusher-gru");
    let c = RolloutConfig {
        branch: Some(10),
        temperature: 1.25,
        ..config(EnvId::PusherV5, &gru, 7, 3)
    };
    let (fast, slow, t) = both(&c, &gru);
    same("Pusher GRU, groups of three", &fast, &slow);
    // A categorical policy (CartPole): its greedy prefix, then sampled windows.
    let cartpole = dir.path().join("cartpole");
    pairlab::policy::CategoricalMlp::with_init(
        EnvSpec::new(EnvId::CartPoleV1),
        &[16],
        pairlab::policy::Activation::Tanh,
        |_, shape| candle_core::Tensor::rand(-1f32, 1.0, shape, &candle_core::Device::Cpu),
    )
    .unwrap()
    .save(&cartpole)
    .unwrap();
    let c = RolloutConfig {
        branch: Some(3),
        ..config(EnvId::CartPoleV1, &cartpole, 12, 2)
    };
    let (fast, slow, _) = both(&c, &cartpole);
    same("CartPole categorical", &fast, &slow);
    assert!(
        t.iter().any(|t| t.noise_window.unwrap()[0] > 32),
        "a window past the first snapshot"
    );
}
