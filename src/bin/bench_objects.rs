//! Object-store speed, the data dir against an S3-compatible bucket in the same run
//! (docs/perf.md). Stores `--count` objects of `--kib` KiB (a labeling clip is ~100-400 KiB),
//! then reads them back three ways: from disk, from the bucket into an empty cache (what a
//! server or worker pays the first time), and from that cache. Prints each rate and the
//! bucket's ratios to disk.
//!
//! The bucket comes from the usual variables (`AWS_ENDPOINT_URL`, `AWS_ACCESS_KEY_ID`,
//! `AWS_SECRET_ACCESS_KEY`) and `--bucket`; `scripts/bench_objects.sh` starts a SeaweedFS
//! `weed mini` on loopback and runs this against it.

use std::time::Instant;

use pairlab::data::objects::{Objects, ObjectsUrl};

fn arg(name: &str, default: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
        .unwrap_or_else(|| default.to_string())
}

fn main() {
    let count: usize = arg("--count", "200").parse().expect("--count N");
    let kib: usize = arg("--kib", "256").parse().expect("--kib N");
    let bucket = arg("--bucket", "pairlab-bench");
    let dir = tempfile::tempdir().expect("a temp dir");
    // Distinct contents (a counter in each), so nothing is deduplicated.
    let blobs: Vec<Vec<u8>> = (0..count)
        .map(|i| {
            let mut b = vec![0u8; kib * 1024];
            for (j, x) in b.iter_mut().enumerate() {
                *x = ((i * 7919 + j * 31) % 251) as u8;
            }
            b[..8].copy_from_slice(&(i as u64).to_le_bytes());
            b
        })
        .collect();
    let mb = (count * kib) as f64 / 1024.0;
    let disk = Objects::open(&dir.path().join("disk")).expect("the data dir");
    let url = ObjectsUrl::S3 {
        bucket,
        prefix: format!("bench-{}", std::process::id()),
    };
    // A server just started may not have made its bucket yet: up to 30 s.
    let t0 = Instant::now();
    let s3 = loop {
        match Objects::open_url(&dir.path().join("s3"), Some(&url)) {
            Ok(o) => break o,
            Err(e) if t0.elapsed().as_secs() > 30 => panic!("the bucket: {e}"),
            Err(_) => std::thread::sleep(std::time::Duration::from_millis(300)),
        }
    };

    let time = |f: &dyn Fn()| {
        let t = Instant::now();
        f();
        t.elapsed().as_secs_f64()
    };
    let ids: Vec<String> = blobs.iter().map(|b| disk.put(b, "mp4").unwrap()).collect();
    let _ = std::fs::remove_dir_all(dir.path().join("disk"));
    let disk = Objects::open(&dir.path().join("disk")).unwrap();
    let put_disk = time(&|| {
        for b in &blobs {
            disk.put(b, "mp4").unwrap();
        }
    });
    let put_s3 = time(&|| {
        for b in &blobs {
            s3.put(b, "mp4").unwrap();
        }
    });
    let read_disk = time(&|| {
        for id in &ids {
            std::fs::read(disk.local(id, "mp4").unwrap()).unwrap();
        }
    });
    let read_cold = time(&|| {
        for id in &ids {
            std::fs::read(s3.local(id, "mp4").unwrap()).unwrap();
        }
    });
    let read_warm = time(&|| {
        for id in &ids {
            std::fs::read(s3.local(id, "mp4").unwrap()).unwrap();
        }
    });
    let rate = |s: f64| format!("{:8.1} objects/s {:7.1} MiB/s", count as f64 / s, mb / s);
    println!("{count} objects of {kib} KiB, one at a time, on one thread");
    println!("store  disk (fsync'd)          {}", rate(put_disk));
    println!("store  bucket                  {}", rate(put_s3));
    println!("read   disk                    {}", rate(read_disk));
    println!("read   bucket, cold cache      {}", rate(read_cold));
    println!("read   bucket, cached          {}", rate(read_warm));
    println!(
        "ratios (bucket time / disk time): store {:.2}, cold read {:.2}, cached read {:.2}",
        put_s3 / put_disk,
        read_cold / read_disk,
        read_warm / read_disk
    );
}
