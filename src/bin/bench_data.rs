//! Trajectory storage, JSON lines against Parquet, side by side in one run (docs/perf.md):
//! bytes per step, write and read throughput, and what a DPO job spends loading its pairs
//! (the old job wrote a preference file with every trajectory inlined as JSON and parsed it
//! back; the new one names the store's Parquet objects). With `--dpo`, the DPO job's training
//! on the Pusher pairs is timed too, for the share of its time spent loading.
//!
//! `cargo run --release --bin bench_data -- [--pusher-pairs 4500] [--humanoid-pairs 1000] [--dpo]`

use std::path::Path;
use std::time::Instant;

use clap::Parser;
use pairlab::data::export::{ExportItem, Outcome};
use pairlab::data::objects::Objects;
use pairlab::data::prefs::{LabelSource, Provenance, load_pairs};
use pairlab::data::trajectory::{JsonlWriter, ParquetWriter, Trajectory, read_file};
use pairlab::rollout::{PolicyChoice, RolloutConfig, rollout};
use pairlab::sim::{EnvId, EnvSpec};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
struct Args {
    #[arg(long, default_value_t = 4500)]
    pusher_pairs: usize,
    #[arg(long, default_value_t = 1000)]
    humanoid_pairs: usize,
    /// Pusher's pairs come from this policy (the shipped BC base by default, as a DPO job's do).
    #[arg(long, default_value = "assets/pusher-bc")]
    pusher_policy: String,
    /// Also train DPO (default settings) on the Pusher pairs, for the loading share of a job.
    #[arg(long)]
    dpo: bool,
}

fn secs<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let t = Instant::now();
    let r = f();
    (r, t.elapsed().as_secs_f64())
}

fn size(p: &Path) -> u64 {
    std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
}

fn items(ids: &[String]) -> Vec<ExportItem> {
    ids.chunks(2)
        .enumerate()
        .map(|(k, p)| ExportItem {
            pair_id: k as i64,
            source: LabelSource::Synthetic,
            labeler: None,
            first: p[0].clone(),
            second: p[1].clone(),
            outcome: Outcome::First,
            first_on_left: None,
            provenance: Provenance {
                label_id: k as i64,
                labeled_at: 0,
                key: None,
                decision_ms: None,
            },
            segment: None,
        })
        .collect()
}

/// How many times each format's DPO load is timed.
const ROUNDS: usize = 5;

struct Row {
    format: &'static str,
    bytes: u64,
    write_s: f64,
    read_s: f64,
    dpo_load_s: f64,
}

fn bench(env: EnvId, pairs: usize, policy: PolicyChoice, dir: &Path) -> anyhow::Result<f64> {
    let config = RolloutConfig {
        spec: EnvSpec::new(env),
        policy,
        episodes: 2 * pairs,
        seed: 1,
        threads: None,
        temperature: 1.0,
        deterministic: false,
        group: 2,
        branch: None,
        branch_before_end: None,
    };
    let mut ts: Vec<Trajectory> = Vec::with_capacity(2 * pairs);
    let (_, roll_s) = secs(|| {
        rollout(&config, |t| {
            ts.push(t.clone());
            Ok(())
        })
    });
    let steps: usize = ts.iter().map(Trajectory::len).sum();
    println!(
        "{env}: {pairs} pairs, {} episodes, {steps} steps (mean length {:.0}), rolled out in {roll_s:.0} s",
        ts.len(),
        steps as f64 / ts.len() as f64
    );
    let mut rows = Vec::new();
    let mut loads = Vec::new();
    for format in ["jsonl", "parquet"] {
        let file = dir.join(format!("{env}.{format}"));
        let (r, write_s) = secs(|| -> anyhow::Result<()> {
            if format == "jsonl" {
                let mut w = JsonlWriter::create(&file)?;
                for t in &ts {
                    w.write(t)?;
                }
                w.finish()?;
            } else {
                let mut w = ParquetWriter::create(&file)?;
                for t in &ts {
                    w.write(t)?;
                }
                w.finish()?;
            }
            Ok(())
        });
        r?;
        let (back, read_s) = secs(|| read_file(&file));
        anyhow::ensure!(
            back? == ts,
            "{format}: what was read differs from what was written"
        );
        // A DPO job's store: one object per trajectory.
        let data = dir.join(format!("data-{env}-{format}"));
        let objects = Objects::open(&data)?;
        let ids: Vec<String> = ts
            .iter()
            .map(|t| -> anyhow::Result<String> {
                Ok(if format == "jsonl" {
                    objects.put(&serde_json::to_vec(t)?, "json")?
                } else {
                    objects.put_trajectory(t)?
                })
            })
            .collect::<Result<_, _>>()?;
        let job = data.join("jobs").join("1");
        std::fs::create_dir_all(&job)?;
        loads.push((
            format,
            data,
            objects,
            items(&ids),
            job.join("preferences.jsonl"),
        ));
        rows.push(Row {
            format,
            bytes: size(&file),
            write_s,
            read_s,
            dpo_load_s: f64::NAN,
        });
        std::fs::remove_file(&file)?;
    }
    // A DPO job's loading: its preference file, then the pairs. The two formats take turns,
    // ROUNDS times, so a neighbour's load falls on both; the table has each one's median.
    let mut times = vec![Vec::new(); loads.len()];
    for _ in 0..ROUNDS {
        for (k, (format, _, objects, items, prefs)) in loads.iter().enumerate() {
            let (loaded, s) = secs(|| -> anyhow::Result<usize> {
                if *format == "jsonl" {
                    pairlab::project::dataset::write_file(objects, items, prefs)?;
                } else {
                    pairlab::project::dataset::write_refs(objects, items, prefs)?;
                }
                Ok(load_pairs(prefs)?.len())
            });
            anyhow::ensure!(loaded? == pairs);
            times[k].push(s);
        }
    }
    for ((row, mut t), (_, data, ..)) in rows.iter_mut().zip(times).zip(&loads) {
        t.sort_by(f64::total_cmp);
        row.dpo_load_s = t[t.len() / 2];
        println!(
            "{} DPO loads: {}",
            row.format,
            t.iter()
                .map(|x| format!("{x:.2} s"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        std::fs::remove_dir_all(data)?;
    }
    println!(
        "{:8} {:>14} {:>10} {:>12} {:>12} {:>12} {:>12} {:>14}",
        "format",
        "bytes",
        "B/step",
        "write MB/s",
        "write st/s",
        "read MB/s",
        "read st/s",
        "DPO load s"
    );
    for r in &rows {
        let mb = r.bytes as f64 / 1e6;
        println!(
            "{:8} {:>14} {:>10.0} {:>12.1} {:>12.0} {:>12.1} {:>12.0} {:>14.2}",
            r.format,
            r.bytes,
            r.bytes as f64 / steps as f64,
            mb / r.write_s,
            steps as f64 / r.write_s,
            mb / r.read_s,
            steps as f64 / r.read_s,
            r.dpo_load_s
        );
    }
    let (j, p) = (&rows[0], &rows[1]);
    println!(
        "ratios: {:.1}x smaller, write {:.1}x faster, read {:.1}x faster, DPO loading {:.1}x faster\n",
        j.bytes as f64 / p.bytes as f64,
        j.write_s / p.write_s,
        j.read_s / p.read_s,
        j.dpo_load_s / p.dpo_load_s
    );
    Ok(p.dpo_load_s)
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let dir = tempfile::tempdir_in(".")?;
    let pusher_policy = if a.pusher_policy == "random" {
        PolicyChoice::Random
    } else {
        PolicyChoice::Checkpoint(a.pusher_policy.clone().into())
    };
    let load = bench(EnvId::PusherV5, a.pusher_pairs, pusher_policy, dir.path())?;
    bench(
        EnvId::HumanoidV5,
        a.humanoid_pairs,
        PolicyChoice::Random,
        dir.path(),
    )?;
    if a.dpo {
        // The job's own path: pairs from the base, loaded from Parquet objects, DPO's defaults.
        let config = RolloutConfig {
            spec: EnvSpec::new(EnvId::PusherV5),
            policy: PolicyChoice::Checkpoint(a.pusher_policy.clone().into()),
            episodes: 2 * a.pusher_pairs,
            seed: 1,
            threads: None,
            temperature: 1.25,
            deterministic: false,
            group: 2,
            branch: Some(pairlab::rollout::DEFAULT_BRANCH_WINDOW),
            branch_before_end: None,
        };
        let data = dir.path().join("dpo");
        let objects = Objects::open(&data)?;
        let mut ts = Vec::new();
        rollout(&config, |t| {
            ts.push(t.clone());
            Ok(())
        })?;
        let ids: Vec<String> = ts
            .iter()
            .map(|t| objects.put_trajectory(t))
            .collect::<Result<_, _>>()?;
        drop(ts);
        let job = data.join("jobs").join("1");
        std::fs::create_dir_all(&job)?;
        let prefs = job.join("preferences.jsonl");
        let (pairs, load_s) = secs(|| -> anyhow::Result<_> {
            pairlab::project::dataset::write_refs(&objects, &items(&ids), &prefs)?;
            Ok(load_pairs(&prefs)?)
        });
        let pairs = pairs?;
        let c = pairlab::learn::dpo::DpoConfig::default();
        let (r, train_s) = secs(|| {
            pairlab::learn::dpo::train_dpo(Path::new(&a.pusher_policy), &pairs, &c, None, |_| {
                std::ops::ControlFlow::Continue(())
            })
        });
        r?;
        println!(
            "DPO job on {} Pusher pairs (default settings): loading {load_s:.2} s (the table's: {load:.2} s), training and selection {train_s:.0} s: loading is {:.2}% of the job",
            pairs.len(),
            100.0 * load_s / (load_s + train_s)
        );
    }
    Ok(())
}
