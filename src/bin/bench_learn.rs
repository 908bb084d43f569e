//! Optimizer-step time of pairlab's learning code for the paper's shapes, to compare with
//! PyTorch on the same machine (../shared/anchors/bench_torch.py, same shapes and steps):
//!
//! - bc_mlp: Gaussian MLP 23 -> 256 ReLU -> 256 ReLU -> 7, NLL over 64 x 32 = 2048 rows, Adam;
//! - bc_gru: Gaussian GRU 348 -> GRU 256 -> 17, NLL over 64 windows x 32 steps (full BPTT);
//! - dpo_reffree: 32 pairs x 100 steps, one forward of 6400 rows, -log σ(β (lp_w - lp_l));
//! - dpo_ref: the same plus the frozen reference's forward on every step.
//!
//! One step = forward + loss + backward + Adam. Median milliseconds over timed steps, one thread
//! (pairlab's default; `RAYON_NUM_THREADS` changes it). Run:
//! `cargo run --release --bin bench_learn` then
//! `python ../shared/anchors/bench_torch.py --threads 1 --only NAME` in the same sitting.

use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use pairlab::learn::dpo::log_sigmoid;
use pairlab::policy::{GaussianMlp, GaussianPolicy};
use pairlab::sim::rng::NpRandom;
use pairlab::sim::{EnvId, EnvSpec};

// As in the pairlab binary: see src/bin/pairlab/main.rs.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn randn(n: usize, rng: &mut NpRandom, clamp: f32) -> Vec<f32> {
    (0..n)
        .map(|_| (pairlab::policy::standard_normal(rng) as f32).clamp(-clamp, clamp))
        .collect()
}

fn time_steps(name: &str, warmup: usize, steps: usize, mut step: impl FnMut()) {
    for _ in 0..warmup {
        step();
    }
    let mut ms: Vec<f64> = (0..steps)
        .map(|_| {
            let t = Instant::now();
            step();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(|a, b| a.total_cmp(b));
    println!(
        "{{\"bench\": \"{name}\", \"median_ms\": {:.3}, \"p10_ms\": {:.3}, \"p90_ms\": {:.3}, \"n\": {steps}}}",
        ms[ms.len() / 2],
        ms[ms.len() / 10],
        ms[ms.len() * 9 / 10]
    );
}

fn main() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: still single-threaded.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    let dev = Device::Cpu;
    let spec = EnvSpec::new(EnvId::PusherV5);
    let mut rng = NpRandom::from_seed(0);

    // bc_mlp
    let net = GaussianMlp::new(spec, &[256, 256], 0.0, 0).unwrap();
    let obs = Tensor::from_vec(randn(2048 * 23, &mut rng, 1e9), (2048, 23), &dev).unwrap();
    let act = Tensor::from_vec(randn(2048 * 7, &mut rng, 2.0), (2048, 7), &dev).unwrap();
    let mut opt = AdamW::new(
        net.vars(),
        ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    time_steps("bc_mlp", 10, 100, || {
        let loss = net
            .log_prob(&obs, &act)
            .unwrap()
            .mean_all()
            .unwrap()
            .neg()
            .unwrap();
        opt.backward_step(&loss).unwrap();
    });

    // bc_gru: 348 -> GRU 256 -> 17, 64 windows x 32 steps, full BPTT.
    let hspec = EnvSpec::new(EnvId::HumanoidV5);
    let gru = pairlab::policy::gru::GaussianGru::new(hspec, 256, 0.0, 0).unwrap();
    let gobs = Tensor::from_vec(randn(64 * 32 * 348, &mut rng, 1e9), (64, 32, 348), &dev).unwrap();
    let gact = Tensor::from_vec(randn(64 * 32 * 17, &mut rng, 1.0), (64, 32, 17), &dev).unwrap();
    let mut gopt = AdamW::new(
        gru.vars(),
        ParamsAdamW {
            lr: 1e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    time_steps("bc_gru", 3, 20, || {
        let loss = gru
            .log_prob(&gobs, &gact)
            .unwrap()
            .mean_all()
            .unwrap()
            .neg()
            .unwrap();
        gopt.backward_step(&loss).unwrap();
    });

    // dpo_reffree and dpo_ref
    let obs = Tensor::from_vec(randn(6400 * 23, &mut rng, 1e9), (6400, 23), &dev).unwrap();
    let act = Tensor::from_vec(randn(6400 * 7, &mut rng, 2.0), (6400, 7), &dev).unwrap();
    for with_ref in [false, true] {
        let net = GaussianMlp::new(spec, &[256, 256], 0.0, 1).unwrap();
        let reference = GaussianMlp::new(spec, &[256, 256], 0.0, 1).unwrap();
        let mut opt = AdamW::new(
            net.vars(),
            ParamsAdamW {
                lr: 3e-4,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        let name = if with_ref { "dpo_ref" } else { "dpo_reffree" };
        time_steps(name, 5, 50, || {
            let lp = net
                .log_prob(&obs, &act)
                .unwrap()
                .reshape((64, 100))
                .unwrap()
                .sum(1)
                .unwrap();
            let mut margin =
                (lp.narrow(0, 0, 32).unwrap() - lp.narrow(0, 32, 32).unwrap()).unwrap();
            if with_ref {
                let r = reference
                    .log_prob(&obs, &act)
                    .unwrap()
                    .detach()
                    .reshape((64, 100))
                    .unwrap()
                    .sum(1)
                    .unwrap();
                margin = (margin
                    - (r.narrow(0, 0, 32).unwrap() - r.narrow(0, 32, 32).unwrap()).unwrap())
                .unwrap();
            }
            let loss = log_sigmoid(&margin.affine(0.1, 0.0).unwrap())
                .unwrap()
                .mean_all()
                .unwrap()
                .neg()
                .unwrap();
            opt.backward_step(&loss).unwrap();
        });
    }
}
