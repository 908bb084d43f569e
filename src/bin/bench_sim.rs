//! Simulation throughput, as ratios measured in one run (the machine is shared and noisy, so
//! only side-by-side numbers mean anything):
//!
//! - env steps/s of each env against the raw `mj_step` rate on the same model divided by the
//!   frame skip: the physical limit of this design (target >= 0.95);
//! - the same with every core, each running its own env (target: scales with cores);
//! - pairlab against Python Gymnasium 1.4.0's `env.step` loop on the same machine
//!   (`scripts/gym_peer.py bench`, target >= 1.5x single-threaded).
//!
//! The env and its raw limit are measured in alternating short slices (so a neighbour's load hits
//! both alike); the all-core figures run that on every core at once and add the rates up.
//!
//! Run: `make bench` (or `cargo run --release --bin bench_sim -- [--seconds S] [--rounds R] [--no-python]`).
//!
//! `--branch`: instead, the cost of branch pairs at the base's failures (`rollout --group 2
//! --branch 20 --branch-before-end 60` from the shipped Humanoid GRU base, as
//! `scripts/humanoid_failure_dpo.sh` makes them), from snapshots against re-simulating every
//! prefix from reset, in alternating rounds on one thread; the outputs are compared too.

use mujoco_rs::prelude::*;
use pairlab::sim::rng::NpRandom;
use pairlab::sim::{Action, ActionSpace, Env, EnvId, EnvSpec};
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

/// An env stepping with uniform random actions, resetting on episode end (as Gymnasium's
/// benchmark loop does). Actions are drawn up front, outside the timed loop, as in the peer.
struct EnvRunner {
    env: Box<dyn Env>,
    space: ActionSpace,
    boxed: Vec<Vec<f32>>,
    discrete: Vec<u32>,
    episode: u64,
    k: usize,
}

impl EnvRunner {
    fn new(id: EnvId, seed: u64) -> Self {
        let mut env = EnvSpec::new(id).build().expect("env builds");
        let space = env.action_space();
        let mut rng = NpRandom::from_seed(seed);
        let boxed = match &space {
            ActionSpace::Box { low, high } => (0..4096)
                .map(|_| {
                    low.iter()
                        .zip(high)
                        .map(|(&l, &h)| rng.uniform(l as f64, h as f64) as f32)
                        .collect()
                })
                .collect(),
            ActionSpace::Discrete(_) => Vec::new(),
        };
        let discrete = (0..4096).map(|_| (rng.next_f64() * 2.0) as u32).collect();
        env.reset(seed);
        EnvRunner {
            env,
            space,
            boxed,
            discrete,
            episode: seed,
            k: 0,
        }
    }

    /// `n` env steps.
    fn run(&mut self, n: usize) {
        for _ in 0..n {
            self.k = (self.k + 1) % 4096;
            let action = match &self.space {
                ActionSpace::Box { .. } => Action::Box(&self.boxed[self.k]),
                ActionSpace::Discrete(_) => Action::Discrete(self.discrete[self.k]),
            };
            let s = self.env.step(action).expect("valid action");
            if s.terminated || s.truncated {
                self.episode += 1;
                self.env.reset(self.episode);
            }
        }
    }
}

/// Raw `mj_step` on the same model: random controls changed every frame-skip calls,
/// `mj_resetData` every `reset_every` calls. No observation, no reward: the limit.
struct RawRunner {
    data: MjData<Arc<MjModel>>,
    ctrls: Vec<Vec<f64>>,
    reset_every: usize,
    calls: usize,
}

impl RawRunner {
    fn new(id: EnvId, seed: u64) -> Self {
        let xml = match id {
            EnvId::PusherV5 => include_str!(concat!(env!("PAIRLAB_ASSETS"), "/pusher_v5.xml")),
            EnvId::HumanoidV5 => include_str!(concat!(env!("PAIRLAB_ASSETS"), "/humanoid.xml")),
            EnvId::CartPoleV1 | EnvId::Model(_) => unreachable!("the native MuJoCo envs only"),
        };
        let model = Arc::new(MjModel::from_xml_string(xml).expect("model loads"));
        let range = model.actuator_ctrlrange().to_vec();
        let mut rng = NpRandom::from_seed(seed);
        let ctrls = (0..4096)
            .map(|_| range.iter().map(|r| rng.uniform(r[0], r[1])).collect())
            .collect();
        // Random actions end a Humanoid episode every ~22 steps (110 mj_step calls).
        let reset_every = if id == EnvId::HumanoidV5 { 110 } else { 500 };
        RawRunner {
            data: MjData::new(model),
            ctrls,
            reset_every,
            calls: 0,
        }
    }

    /// `n` env steps' worth of raw calls (`n * FRAME_SKIP`).
    fn run(&mut self, n: usize) {
        for _ in 0..n * FRAME_SKIP {
            if self.calls.is_multiple_of(self.reset_every) {
                self.data.reset();
            }
            if self.calls.is_multiple_of(FRAME_SKIP) {
                let c = &self.ctrls[(self.calls / FRAME_SKIP) % self.ctrls.len()];
                self.data.ctrl_mut().copy_from_slice(c);
            }
            self.data.step();
            self.calls += 1;
        }
    }
}

const FRAME_SKIP: usize = 5;

/// Env and raw rates measured in alternating short slices, so that both see the same
/// neighbours: (env steps per second, raw limit in env steps per second), each counted over the
/// wall time of its own slices.
fn env_vs_raw(id: EnvId, seconds: f64, seed: u64) -> (f64, f64) {
    let mut env = EnvRunner::new(id, seed);
    let mut raw = RawRunner::new(id, seed);
    let slice = if id == EnvId::HumanoidV5 { 100 } else { 500 };
    let (mut env_steps, mut env_cpu, mut raw_steps, mut raw_cpu) = (0, 0.0, 0, 0.0);
    while env_cpu + raw_cpu < 2.0 * seconds {
        let t = Instant::now();
        env.run(slice);
        env_cpu += t.elapsed().as_secs_f64();
        env_steps += slice;
        let t = Instant::now();
        raw.run(slice);
        raw_cpu += t.elapsed().as_secs_f64();
        raw_steps += slice;
    }
    (env_steps as f64 / env_cpu, raw_steps as f64 / raw_cpu)
}

/// Runs `f(i)` on `n` threads at once and sums the pairs they return.
fn parallel(n: usize, f: impl Fn(u64) -> (f64, f64) + Sync) -> (f64, f64) {
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..n)
            .map(|i| {
                let f = &f;
                s.spawn(move || f(i as u64))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("bench thread"))
            .fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y))
    })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn python_rates(seconds: f64) -> Option<serde_json::Value> {
    let root = env!("CARGO_MANIFEST_DIR");
    let py = format!("{root}/.deps/venv/bin/python");
    let out = Command::new(&py)
        .args([
            &format!("{root}/scripts/gym_peer.py"),
            "bench",
            "--seconds",
            &seconds.to_string(),
        ])
        .output();
    match out {
        Ok(o) if o.status.success() => serde_json::from_slice(&o.stdout).ok(),
        Ok(o) => {
            eprintln!("python peer failed: {}", String::from_utf8_lossy(&o.stderr));
            None
        }
        Err(e) => {
            eprintln!("python peer not runnable ({py}: {e}); run `make setup`");
            None
        }
    }
}

/// `--branch`: failure pairs from snapshots against re-simulated prefixes (see the top).
fn branch_bench(rounds: usize, pairs: usize) {
    use pairlab::rollout::{PolicyChoice, RolloutConfig, rollout_resimulated, rollout_with};
    let base = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/humanoid-bc");
    let net = pairlab::policy::AnyPolicy::load(&base).expect("the shipped Humanoid base loads");
    let config = RolloutConfig {
        spec: EnvSpec::new(EnvId::HumanoidV5),
        policy: PolicyChoice::Checkpoint(base.clone()),
        episodes: 2 * pairs,
        seed: 3_000_000,
        threads: Some(1),
        temperature: 0.33,
        deterministic: false,
        group: 2,
        branch: Some(20),
        branch_before_end: Some(60),
    };
    println!(
        "bench_sim --branch: {pairs} Humanoid failure pairs (branch 20, before end 60, T 0.33, assets/humanoid-bc), one thread, {rounds} alternating rounds"
    );
    let mut ratios = Vec::new();
    for round in 0..rounds {
        let mut a = Vec::new();
        let mut b = Vec::new();
        let t0 = Instant::now();
        let s = rollout_with(&config, Some(net.as_policy_ref()), |t| {
            a.push(serde_json::to_string(t).expect("serializes"));
            Ok(())
        })
        .expect("rollout");
        let fast = t0.elapsed().as_secs_f64();
        let t0 = Instant::now();
        rollout_resimulated(&config, Some(net.as_policy_ref()), |t| {
            b.push(serde_json::to_string(t).expect("serializes"));
            Ok(())
        })
        .expect("rollout");
        let slow = t0.elapsed().as_secs_f64();
        assert!(a == b, "the two paths differ");
        ratios.push(slow / fast);
        println!(
            "round {round}: snapshots {fast:.2} s, re-simulated {slow:.2} s: {:.2}x faster ({} steps written, identical output)",
            slow / fast,
            s.steps
        );
    }
    ratios.sort_by(f64::total_cmp);
    println!("median: {:.2}x", ratios[ratios.len() / 2]);
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.iter().any(|a| a == "--branch") {
        let pairs = args
            .iter()
            .position(|a| a == "--pairs")
            .and_then(|i| args.get(i + 1))
            .and_then(|s| s.parse().ok())
            .unwrap_or(20);
        let rounds = args
            .iter()
            .position(|a| a == "--rounds")
            .and_then(|i| args.get(i + 1))
            .and_then(|s| s.parse().ok())
            .unwrap_or(3);
        return branch_bench(rounds, pairs);
    }
    let seconds: f64 = args
        .iter()
        .position(|a| a == "--seconds")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(1.0);
    let with_python = !args.iter().any(|a| a == "--no-python");
    let rounds: usize = args
        .iter()
        .position(|a| a == "--rounds")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "bench_sim: {seconds} s per measurement, median of {rounds} alternating rounds, {cores} cores, loadavg {}",
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );

    // Every round measures everything once, the Python peer included, so each ratio compares
    // numbers taken close together; the table shows medians over rounds of rates and of ratios.
    #[derive(Default)]
    struct Series {
        env1: Vec<f64>,
        raw1: Vec<f64>,
        envn: Vec<f64>,
        rawn: Vec<f64>,
        gym: Vec<f64>,
        ratio1: Vec<f64>,
        ration: Vec<f64>,
        scaling: Vec<f64>,
        vs_gym: Vec<f64>,
        limit_vs_gym: Vec<f64>,
    }
    let mut series: Vec<Series> = EnvId::ALL.iter().map(|_| Series::default()).collect();
    for r in 0..rounds {
        let py = if with_python {
            python_rates(seconds)
        } else {
            None
        };
        for (k, id) in EnvId::ALL.into_iter().enumerate() {
            let s = &mut series[k];
            let mujoco = id != EnvId::CartPoleV1;
            let seed = r as u64;
            let (e1, r1, en, rn) = if mujoco {
                let (e1, r1) = env_vs_raw(id, seconds, seed);
                let (en, rn) = parallel(cores, |i| env_vs_raw(id, seconds, 100 * seed + i));
                (e1, r1, en, rn)
            } else {
                let one = |seed| {
                    let mut env = EnvRunner::new(id, seed);
                    let t = Instant::now();
                    let mut n = 0;
                    while t.elapsed().as_secs_f64() < seconds {
                        env.run(10_000);
                        n += 10_000;
                    }
                    (n as f64 / t.elapsed().as_secs_f64(), 0.0)
                };
                (
                    one(seed).0,
                    0.0,
                    parallel(cores, |i| one(100 * seed + i)).0,
                    0.0,
                )
            };
            s.env1.push(e1);
            s.envn.push(en);
            s.scaling.push(en / e1);
            if mujoco {
                s.raw1.push(r1);
                s.rawn.push(rn);
                s.ratio1.push(e1 / r1);
                s.ration.push(en / rn);
            }
            if let Some(g) = py
                .as_ref()
                .and_then(|p| p.get(id.as_str()))
                .and_then(|v| v.as_f64())
            {
                s.gym.push(g);
                s.vs_gym.push(e1 / g);
                if mujoco {
                    s.limit_vs_gym.push(r1 / g);
                }
            }
        }
        eprintln!("round {} of {rounds} done", r + 1);
    }
    let med = |v: &Vec<f64>, prec: usize| {
        if v.is_empty() {
            "-".to_string()
        } else {
            format!("{:.*}", prec, median(v.clone()))
        }
    };
    println!(
        "\n{:12} {:>11} {:>11} {:>7} {:>11} {:>11} {:>7} {:>8} {:>10} {:>7} {:>9}",
        "env",
        "env/s 1t",
        "mj/5 1t",
        "ratio",
        format!("env/s {cores}t"),
        format!("mj/5 {cores}t"),
        "ratio",
        "scaling",
        "gym/s 1t",
        "vs gym",
        "limit/gym"
    );
    for (id, s) in EnvId::ALL.into_iter().zip(&series) {
        println!(
            "{:12} {:>11} {:>11} {:>7} {:>11} {:>11} {:>7} {:>8} {:>10} {:>7} {:>9}",
            id.as_str(),
            med(&s.env1, 0),
            med(&s.raw1, 0),
            med(&s.ratio1, 3),
            med(&s.envn, 0),
            med(&s.rawn, 0),
            med(&s.ration, 3),
            med(&s.scaling, 2),
            med(&s.gym, 0),
            med(&s.vs_gym, 2),
            med(&s.limit_vs_gym, 2),
        );
    }
    println!();
    for (id, s) in EnvId::ALL.into_iter().zip(&series) {
        let all = |v: &Vec<f64>| {
            v.iter()
                .map(|x| format!("{x:.3}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        println!(
            "{:12} per round: ratio 1t [{}]  ratio {cores}t [{}]  vs gym [{}]",
            id.as_str(),
            all(&s.ratio1),
            all(&s.ration),
            all(&s.vs_gym)
        );
    }
    println!(
        "\nenv/s: env steps per second; mj/5: raw mj_step calls per second / frame skip 5 (the limit).\n\
         ratio = env/s / (mj/5), target >= 0.95; scaling = all-core env/s / 1-thread env/s;\n\
         vs gym = pairlab 1 thread / Gymnasium 1 thread (same round), target >= 1.5;\n\
         limit/gym = raw mj_step limit / Gymnasium: the most any env with these physics can gain."
    );
}
