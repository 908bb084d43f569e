//! Gymnasium parity: pairlab's envs against trajectories that Gymnasium 1.4.0 + MuJoCo 3.17.0
//! recorded themselves (`scripts/gym_peer.py record`, see docs/formats.md). Same seed, same
//! float32 actions => same initial state, observations, rewards, reward terms, physics state
//! and episode ends, every step, to 1e-9 (in practice the differences are exactly zero).

use std::io::{BufRead, BufReader};
use std::path::PathBuf;

use pairlab::sim::rng::NpRandom;
use pairlab::sim::{Action, EnvId, EnvSpec, HumanoidObs};
use serde::Deserialize;

const TOL: f64 = 1e-9;

#[derive(Deserialize)]
struct Fixture {
    env_id: EnvId,
    seed: u64,
    qpos0: Vec<f64>,
    qvel0: Vec<f64>,
    observations: Vec<Vec<f64>>,
    actions: serde_json::Value,
    rewards: Vec<f64>,
    reward_terms: std::collections::BTreeMap<String, Vec<f64>>,
    qpos: Vec<Vec<f64>>,
    qvel: Vec<Vec<f64>>,
    step_terminated: Vec<bool>,
    step_truncated: Vec<bool>,
    #[serde(default)]
    observations_376: Option<Vec<Vec<f64>>>,
}

fn fixtures(name: &str) -> Vec<Fixture> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/gym")
        .join(name);
    let file = std::fs::File::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    BufReader::new(flate2::read::GzDecoder::new(file))
        .lines()
        .map(|l| serde_json::from_str(&l.unwrap()).unwrap())
        .collect()
}

/// Largest absolute difference; a length mismatch fails outright.
fn diff(what: &str, a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "{what}: lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[derive(Default, Debug)]
struct MaxDiff {
    reset: f64,
    obs: f64,
    reward: f64,
    terms: f64,
    state: f64,
    obs376: f64,
    steps: usize,
}

fn check(fx: &Fixture) -> MaxDiff {
    let mut spec = EnvSpec::new(fx.env_id);
    let mut env = spec.build().unwrap();
    let mut v4 = fx.observations_376.as_ref().map(|_| {
        spec.humanoid_obs = HumanoidObs::V4;
        spec.build().unwrap()
    });
    let mut m = MaxDiff::default();
    let ctx = format!("{} seed {}", fx.env_id, fx.seed);
    let obs0 = env.reset(fx.seed);
    let s0 = env.state();
    m.reset = diff(&ctx, &s0.qpos, &fx.qpos0)
        .max(diff(&ctx, &s0.qvel, &fx.qvel0))
        .max(diff(&ctx, &obs0, &fx.observations[0]));
    if let (Some(e), Some(o)) = (v4.as_mut(), &fx.observations_376) {
        m.obs376 = diff(&ctx, &e.reset(fx.seed), &o[0]);
    }
    let names = env.reward_terms();
    let mut sorted: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    sorted.sort();
    assert_eq!(
        sorted,
        fx.reward_terms.keys().cloned().collect::<Vec<_>>(),
        "{ctx}: reward term names"
    );
    for t in 0..fx.rewards.len() {
        let ctx = format!("{ctx} step {t}");
        let step = match fx.env_id {
            EnvId::CartPoleV1 => {
                let a = fx.actions[t].as_u64().unwrap() as u32;
                env.step(Action::Discrete(a)).unwrap()
            }
            _ => {
                let a: Vec<f32> = serde_json::from_value(fx.actions[t].clone()).unwrap();
                if let Some(e) = v4.as_mut() {
                    let s = e.step(Action::Box(&a)).unwrap();
                    m.obs376 = m.obs376.max(diff(
                        &ctx,
                        &s.obs,
                        &fx.observations_376.as_ref().unwrap()[t + 1],
                    ));
                }
                env.step(Action::Box(&a)).unwrap()
            }
        };
        m.obs = m.obs.max(diff(&ctx, &step.obs, &fx.observations[t + 1]));
        m.reward = m.reward.max((step.reward - fx.rewards[t]).abs());
        for (k, name) in names.iter().enumerate() {
            m.terms = m
                .terms
                .max((step.terms[k] - fx.reward_terms[*name][t]).abs());
        }
        let s = env.state();
        m.state = m.state.max(diff(&ctx, &s.qpos, &fx.qpos[t + 1])).max(diff(
            &ctx,
            &s.qvel,
            &fx.qvel[t + 1],
        ));
        assert_eq!(step.terminated, fx.step_terminated[t], "{ctx}: terminated");
        assert_eq!(step.truncated, fx.step_truncated[t], "{ctx}: truncated");
        m.steps += 1;
    }
    let all = [m.reset, m.obs, m.reward, m.terms, m.state, m.obs376];
    assert!(
        all.iter().all(|d| *d <= TOL),
        "{ctx}: differences above {TOL}: {m:?}"
    );
    eprintln!("{ctx}: {m:?}");
    m
}

#[test]
fn pusher_matches_gymnasium() {
    let fx = fixtures("pusher.json.gz");
    assert!(fx.len() >= 4);
    for f in &fx {
        let m = check(f);
        assert_eq!(m.steps, 100, "a full Pusher episode");
        assert!(*f.step_truncated.last().unwrap());
    }
}

#[test]
fn humanoid_matches_gymnasium_through_falls_and_floor_contact() {
    let fx = fixtures("humanoid.json.gz");
    let mut lying = false;
    for f in &fx {
        check(f);
        assert!(f.step_terminated.iter().any(|t| *t), "every fixture falls");
        // The long one goes on until the torso is near the floor.
        lying |= f.qpos.iter().any(|q| q[2] < 0.3);
    }
    assert!(lying, "one fixture lies on the floor");
    assert!(
        fx.iter().any(|f| f.observations_376.is_some()),
        "the v4 layout is checked"
    );
}

#[test]
fn cartpole_matches_gymnasium() {
    let fx = fixtures("cartpole.json.gz");
    for f in &fx {
        check(f);
    }
    assert!(
        fx.iter().any(|f| f.rewards.len() == 500),
        "one episode reaches the time limit"
    );
}

#[test]
fn numpy_generator_matches_numpy() {
    #[derive(Deserialize)]
    struct Draws {
        seed: String,
        raw_u64: Vec<String>,
        uniform_m03_02: Vec<f64>,
    }
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/gym/numpy_rng.json");
    let draws: Vec<Draws> = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert!(draws.len() >= 8);
    for d in draws {
        let seed: u64 = d.seed.parse().unwrap();
        let mut r = NpRandom::from_seed(seed);
        let raw: Vec<String> = (0..d.raw_u64.len())
            .map(|_| r.next_u64().to_string())
            .collect();
        assert_eq!(raw, d.raw_u64, "seed {seed}: raw words");
        let mut r = NpRandom::from_seed(seed);
        for (i, want) in d.uniform_m03_02.iter().enumerate() {
            assert_eq!(r.uniform(-0.3, 0.2), *want, "seed {seed}: uniform draw {i}");
        }
    }
}
