//! Simulation throughput, as ratios measured in one run (the machine is shared and noisy, so
//! only side-by-side numbers mean anything):
//!
//! - env steps/s of each env against the raw `mj_step` rate on the same model divided by the
//!   frame skip: the physical limit of this design (target >= 0.95);
//! - the same with every core, each running its own env (target: scales with cores);
//! - pairlab against Python Gymnasium 1.4.0's `env.step` loop on the same machine
//!   (`scripts/gym_peer.py bench`, target >= 1.5x single-threaded).
//!
//! Run: `make bench` (or `cargo run --release --bin bench_sim -- [--seconds S] [--no-python]`).

use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mujoco_rs::prelude::*;
use pairlab::sim::rng::NpRandom;
use pairlab::sim::{Action, ActionSpace, EnvId, EnvSpec};

/// Env steps per second with uniform random actions, resetting on episode end (as Gymnasium's
/// benchmark loop does).
fn env_rate(id: EnvId, seconds: f64, seed: u64) -> f64 {
    let mut env = EnvSpec::new(id).build().expect("env builds");
    let space = env.action_space();
    let mut rng = NpRandom::from_seed(seed);
    // Actions drawn up front, outside the timed loop, as in the Python peer.
    let n_actions = 4096;
    let boxed: Vec<Vec<f32>> = match &space {
        ActionSpace::Box { low, high } => (0..n_actions)
            .map(|_| {
                low.iter()
                    .zip(high)
                    .map(|(&l, &h)| rng.uniform(l as f64, h as f64) as f32)
                    .collect()
            })
            .collect(),
        ActionSpace::Discrete(_) => Vec::new(),
    };
    let discrete: Vec<u32> = (0..n_actions)
        .map(|_| (rng.next_f64() * 2.0) as u32)
        .collect();
    env.reset(seed);
    let mut episode = seed;
    let (mut steps, t0) = (0usize, Instant::now());
    let budget = Duration::from_secs_f64(seconds);
    loop {
        for i in 0..256 {
            let k = (steps + i) % n_actions;
            let action = match &space {
                ActionSpace::Box { .. } => Action::Box(&boxed[k]),
                ActionSpace::Discrete(_) => Action::Discrete(discrete[k]),
            };
            let s = env.step(action).expect("valid action");
            if s.terminated || s.truncated {
                episode += 1;
                env.reset(episode);
            }
        }
        steps += 256;
        if t0.elapsed() >= budget {
            return steps as f64 / t0.elapsed().as_secs_f64();
        }
    }
}

/// Raw `mj_step` calls per second on the same model: random controls changed every frame-skip
/// calls, `mj_resetData` every `reset_every` calls. No observation, no reward: the limit.
fn raw_mj_step_rate(id: EnvId, seconds: f64, seed: u64, reset_every: usize) -> f64 {
    let xml = match id {
        EnvId::PusherV5 => include_str!(concat!(env!("PAIRLAB_ASSETS"), "/pusher_v5.xml")),
        EnvId::HumanoidV5 => include_str!(concat!(env!("PAIRLAB_ASSETS"), "/humanoid.xml")),
        EnvId::CartPoleV1 => unreachable!("CartPole has no MuJoCo model"),
    };
    let model = Arc::new(MjModel::from_xml_string(xml).expect("model loads"));
    let mut data = MjData::new(model.clone());
    let range = model.actuator_ctrlrange().to_vec();
    let mut rng = NpRandom::from_seed(seed);
    let ctrls: Vec<Vec<f64>> = (0..4096)
        .map(|_| range.iter().map(|r| rng.uniform(r[0], r[1])).collect())
        .collect();
    let (mut calls, t0) = (0usize, Instant::now());
    let budget = Duration::from_secs_f64(seconds);
    loop {
        for _ in 0..256 {
            if calls % reset_every == 0 {
                data.reset();
            }
            if calls % 5 == 0 {
                data.ctrl_mut()
                    .copy_from_slice(&ctrls[(calls / 5) % ctrls.len()]);
            }
            data.step();
            calls += 1;
        }
        if t0.elapsed() >= budget {
            return calls as f64 / t0.elapsed().as_secs_f64();
        }
    }
}

/// Runs `f` on `n` threads at once; returns the summed rate.
fn parallel(n: usize, f: impl Fn(u64) -> f64 + Sync) -> f64 {
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..n)
            .map(|i| {
                s.spawn({
                    let f = &f;
                    move || f(i as u64)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("bench thread"))
            .sum()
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

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seconds: f64 = args
        .iter()
        .position(|a| a == "--seconds")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(2.0);
    let with_python = !args.iter().any(|a| a == "--no-python");
    let rounds = 3;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "bench_sim: {seconds} s per measurement, median of {rounds} alternating rounds, {cores} cores, loadavg {}",
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );

    let py = if with_python {
        python_rates(seconds)
    } else {
        None
    };
    println!(
        "\n{:12} {:>12} {:>14} {:>7} {:>14} {:>14} {:>7} {:>9} {:>12} {:>8}",
        "env",
        "env step/s",
        "mj_step/s /5",
        "ratio",
        "env step/s",
        "mj_step/s/5",
        "ratio",
        "scaling",
        "gym step/s",
        "vs gym"
    );
    println!(
        "{:12} {:>12} {:>14} {:>7} {:>14} {:>14} {:>7} {:>9}",
        "",
        "1 thread",
        "1 thread",
        "",
        format!("{cores} threads"),
        format!("{cores} threads"),
        "",
        ""
    );
    for id in EnvId::ALL {
        let mujoco = id != EnvId::CartPoleV1;
        let reset_every = if id == EnvId::HumanoidV5 { 110 } else { 500 };
        let (mut env1, mut raw1, mut envn, mut rawn) = (vec![], vec![], vec![], vec![]);
        for r in 0..rounds {
            env1.push(env_rate(id, seconds, r as u64));
            if mujoco {
                raw1.push(raw_mj_step_rate(id, seconds, r as u64, reset_every) / 5.0);
            }
            envn.push(parallel(cores, |i| {
                env_rate(id, seconds, 100 * r as u64 + i)
            }));
            if mujoco {
                rawn.push(parallel(cores, |i| raw_mj_step_rate(id, seconds, i, reset_every)) / 5.0);
            }
        }
        let (e1, en) = (median(env1), median(envn));
        let gym = py
            .as_ref()
            .and_then(|p| p.get(id.as_str()))
            .and_then(|v| v.as_f64());
        let vs_gym = gym.map_or("-".to_string(), |g| format!("{:.2}x", e1 / g));
        let gym_s = gym.map_or("-".to_string(), |g| format!("{g:.0}"));
        if mujoco {
            let (r1, rn) = (median(raw1), median(rawn));
            println!(
                "{:12} {:>12.0} {:>14.0} {:>7.3} {:>14.0} {:>14.0} {:>7.3} {:>8.2}x {:>12} {:>8}",
                id.as_str(),
                e1,
                r1,
                e1 / r1,
                en,
                rn,
                en / rn,
                en / e1,
                gym_s,
                vs_gym
            );
        } else {
            println!(
                "{:12} {:>12.0} {:>14} {:>7} {:>14.0} {:>14} {:>7} {:>8.2}x {:>12} {:>8}",
                id.as_str(),
                e1,
                "-",
                "-",
                en,
                "-",
                "-",
                en / e1,
                gym_s,
                vs_gym
            );
        }
    }
    println!(
        "\nratio = env steps/s / (raw mj_step/s / frame_skip 5); target >= 0.95. scaling = all-core env rate / 1-thread rate. vs gym target >= 1.5x."
    );
}
