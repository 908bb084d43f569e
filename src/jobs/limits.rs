//! Resource bounds of job parameters, in one place. Every count a job takes has a range (a
//! request outside it is refused at queue time, naming the parameter and the range), and the
//! jobs that hold or write data in proportion to a parameter have their memory and disk
//! estimated against what this machine has free, at queue time and again when the job starts.

use std::path::Path;

use crate::sim::EnvId;

/// What this machine has, read when a job is queued or starts.
#[derive(Clone, Copy, Debug)]
pub struct Machine {
    /// `MemAvailable` of /proc/meminfo.
    pub mem_available: u64,
    /// Free bytes on the data dir's file system (for unprivileged users).
    pub disk_free: u64,
    pub cores: usize,
}

impl Machine {
    /// Reads the machine; `data` is where jobs write. Unknown figures count as unlimited
    /// (the checks then rely on the ranges alone) and are logged.
    pub fn read(data: &Path) -> Machine {
        let mem_available = std::fs::read_to_string("/proc/meminfo")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("MemAvailable:"))
                    .and_then(|l| l.split_whitespace().nth(1))
                    .and_then(|kb| kb.parse::<u64>().ok())
            })
            .map(|kb| kb * 1024);
        let disk_free = disk_free(data);
        if mem_available.is_none() || disk_free.is_none() {
            tracing::warn!(
                "job limits: free memory {mem_available:?}, free disk {disk_free:?}: unknown figures are not checked"
            );
        }
        Machine {
            mem_available: mem_available.unwrap_or(u64::MAX),
            disk_free: disk_free.unwrap_or(u64::MAX),
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        }
    }

    /// A machine without limits: only the ranges and settings are checked (tests).
    pub fn unlimited() -> Machine {
        Machine {
            mem_available: u64::MAX,
            disk_free: u64::MAX,
            cores: 1,
        }
    }
}

fn disk_free(path: &Path) -> Option<u64> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let c = CString::new(path.as_os_str().as_bytes()).ok()?;
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c` is a valid NUL-terminated path and `s` a writable statvfs.
    let r = unsafe { libc::statvfs(c.as_ptr(), &mut s) };
    (r == 0).then(|| s.f_bavail as u64 * s.f_frsize as u64)
}

/// Share of the free memory one job may plan to hold: the server, the labeling writer and a
/// second job keep the rest.
pub const MEMORY_SHARE: f64 = 0.5;
/// Share of the free disk one job may plan to write.
pub const DISK_SHARE: f64 = 0.8;

/// Episodes of one evaluation: its 95% CI shrinks as 1/sqrt(n), and at a million it is
/// already ±0.01 on Pusher-v5 (std ≈ 5); more only costs hours (about an hour per million
/// Pusher episodes on 2 cores).
pub const MAX_EPISODES: usize = 1_000_000;
/// Epochs of a training run (the paper: 10 for DPO; BC converges in tens).
pub const MAX_EPOCHS: usize = 10_000;
/// Minibatch size: beyond a million rows one batch no longer fits in a few GB.
pub const MAX_BATCH: usize = 1_000_000;
/// Environment steps of one PPO run (SB3's Humanoid setting is 10 million).
pub const MAX_STEPS: usize = 1_000_000_000;
/// Preference pairs one job rolls out, renders or selects from (then also bounded by memory
/// and disk below).
pub const MAX_PAIRS: usize = 1_000_000;
/// Rounds of an iterative active-learning job.
pub const MAX_ROUNDS: usize = 1_000;

/// A parameter in `lo..=hi`, or the refusal naming it and its range.
pub fn range(name: &str, v: usize, lo: usize, hi: usize) -> Result<(), String> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(format!("{name} must be {lo} to {hi}, got {v}"))
    }
}

/// JSON-lines bytes per environment step as pairlab writes them (measured: 960 Pusher,
/// 6,980 Humanoid; docs/perf.md), rounded up.
pub fn json_bytes_per_step(env: EnvId) -> u64 {
    match env {
        EnvId::PusherV5 => 1_000,
        EnvId::HumanoidV5 => 7_000,
        EnvId::CartPoleV1 => 200,
        // About 20 bytes per number of a step's observation, state and action.
        EnvId::Model(_) => crate::sim::EnvSpec::new(env).dims().map_or(7_000, |d| {
            20 * (d.obs + d.nq + d.nv + d.action.unwrap_or(1)) as u64 + 200
        }),
    }
}

/// Longest episode of `env` (its time limit; 1,000 where the env cannot be built).
pub fn max_steps(env: EnvId) -> u64 {
    crate::sim::EnvSpec::new(env)
        .build()
        .map_or(1_000, |e| e.max_episode_steps() as u64)
}

/// Bytes of a rendered trajectory: video and poster at the default size, about 4 KB a frame
/// (an upper figure for the default 480x480 preset).
pub fn video_bytes(env: EnvId) -> u64 {
    4_000 * (max_steps(env) + 1)
}

/// What a job plans to hold and write.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Estimate {
    pub memory: u64,
    pub disk: u64,
}

impl Estimate {
    /// `pairs` pairs of `env` rolled out, kept in memory while their records are made
    /// (about 1.3x the file, measured), written as JSON lines and, with `render`, as videos.
    pub fn pairs(env: EnvId, pairs: usize, render: bool) -> Estimate {
        let file = (2 * pairs as u64).saturating_mul(max_steps(env) * json_bytes_per_step(env));
        Estimate {
            memory: (file / 10).saturating_mul(13),
            disk: file.saturating_add(if render {
                (2 * pairs as u64).saturating_mul(video_bytes(env))
            } else {
                0
            }),
        }
    }

    /// PPO's rollout buffer and envs: `n_envs x 2048` rows of observations, actions, rewards,
    /// values and log-probabilities as f32, plus about 4 MB per MuJoCo env.
    pub fn ppo(n_envs: usize, obs_dim: usize, act_dim: usize) -> Estimate {
        let row = 4 * (obs_dim + act_dim + 4) as u64;
        Estimate {
            memory: (n_envs as u64).saturating_mul(2048 * row + 4_000_000),
            disk: 0,
        }
    }

    /// SAC's replay buffer (observations, next observations, actions, reward and termination
    /// as f32) plus about 50 MB of networks and env, held in memory and written with each
    /// resume checkpoint (twice while one replaces the other).
    pub fn sac(buffer: usize, obs_dim: usize, act_dim: usize) -> Estimate {
        let bytes = (buffer as u64).saturating_mul(4 * (2 * obs_dim + act_dim + 2) as u64);
        Estimate {
            memory: bytes.saturating_add(50_000_000),
            disk: bytes.saturating_mul(2),
        }
    }

    /// Refuses what does not fit in this machine's free memory and disk shares.
    pub fn fits(self, what: &str, m: &Machine) -> Result<(), String> {
        let gb = |b: u64| b as f64 / 1e9;
        let mem = (m.mem_available as f64 * MEMORY_SHARE) as u64;
        if self.memory > mem {
            return Err(format!(
                "{what} would hold about {:.1} GB in memory; this machine has {:.1} GB free and a job may plan {:.0}% of it",
                gb(self.memory),
                gb(m.mem_available),
                100.0 * MEMORY_SHARE
            ));
        }
        let disk = (m.disk_free as f64 * DISK_SHARE) as u64;
        if self.disk > disk {
            return Err(format!(
                "{what} would write about {:.1} GB; the data dir's disk has {:.1} GB free and a job may plan {:.0}% of it",
                gb(self.disk),
                gb(m.disk_free),
                100.0 * DISK_SHARE
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_name_the_parameter_and_the_bounds() {
        assert!(range("episodes", 2, 2, 10).is_ok());
        assert!(range("episodes", 10, 2, 10).is_ok());
        let e = range("episodes", 10_000_000_000_000, 2, MAX_EPISODES).unwrap_err();
        assert_eq!(e, "episodes must be 2 to 1000000, got 10000000000000");
    }

    #[test]
    fn estimates_against_a_small_machine() {
        let m = Machine {
            mem_available: 24_000_000_000,
            disk_free: 29_000_000_000,
            cores: 2,
        };
        // The 100,000 Pusher pairs: ~20 GB of JSON, ~26 GB in memory.
        let e = Estimate::pairs(EnvId::PusherV5, 100_000, true);
        assert_eq!(e.disk, 20_000_000_000 + 200_000 * 404_000);
        let err = e.fits("generate_pairs of 100000 pairs", &m).unwrap_err();
        assert!(
            err.contains("26.0 GB in memory") && err.contains("24.0 GB free"),
            "{err}"
        );
        assert!(
            Estimate::pairs(EnvId::PusherV5, 1_000, true)
                .fits("x", &m)
                .is_ok()
        );
        // Memory fits but the videos do not.
        let low_disk = Machine {
            disk_free: 1_000_000_000,
            ..m
        };
        let err = Estimate::pairs(EnvId::PusherV5, 5_000, true)
            .fits("render", &low_disk)
            .unwrap_err();
        assert!(err.contains("write about"), "{err}");
        // 100 billion PPO envs: refused by memory long before they are built.
        assert!(
            Estimate::ppo(100_000_000_000, 348, 17)
                .fits("ppo", &m)
                .is_err()
        );
        assert!(Estimate::ppo(8, 348, 17).fits("ppo", &m).is_ok());
    }

    #[test]
    fn this_machine_reads() {
        let m = Machine::read(Path::new("."));
        assert!(m.mem_available > 0 && m.disk_free > 0 && m.cores >= 1);
    }
}
