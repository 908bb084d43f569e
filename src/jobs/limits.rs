//! Resource bounds of job parameters, in one place. Every count a job takes has a range (a
//! request outside it is refused at queue time, naming the parameter and the range), and the
//! jobs that hold or write data in proportion to a parameter have their memory and disk
//! estimated against what this machine has free, at queue time and again when the job starts.

use std::path::Path;

use super::JobError;
use crate::sim::EnvId;

/// What this machine has, read when a job is queued or starts.
#[derive(Clone, Copy, Debug)]
pub struct Machine {
    /// `MemAvailable` of /proc/meminfo, or what the process's memory cgroup still allows where
    /// that is less ([`cgroup_available`]).
    pub mem_available: u64,
    /// `mem_available` is the memory cgroup's figure (not the host's).
    pub mem_cgroup: bool,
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
        let cgroup = std::fs::read_to_string("/proc/self/cgroup")
            .ok()
            .zip(std::fs::read_to_string("/proc/self/mountinfo").ok())
            .and_then(|(c, m)| cgroup_available(&c, &m));
        let mem_cgroup = cgroup.is_some_and(|c| mem_available.is_none_or(|m| c < m));
        let mem_available = if mem_cgroup { cgroup } else { mem_available };
        let disk_free = disk_free(data);
        if mem_available.is_none() || disk_free.is_none() {
            tracing::warn!(
                "job limits: free memory {mem_available:?}, free disk {disk_free:?}: unknown figures are not checked"
            );
        }
        Machine {
            mem_available: mem_available.unwrap_or(u64::MAX),
            mem_cgroup,
            disk_free: disk_free.unwrap_or(u64::MAX),
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        }
    }

    /// A machine without limits: only the ranges and settings are checked (tests).
    pub fn unlimited() -> Machine {
        Machine {
            mem_available: u64::MAX,
            mem_cgroup: false,
            disk_free: u64::MAX,
            cores: 1,
        }
    }
}

/// What the memory cgroups this process lives in still allow it: the least `limit - working
/// set` over its cgroup and every ancestor that has a limit (cgroup v2: `memory.max` and
/// `memory.current`; v1: `memory.limit_in_bytes` and `memory.usage_in_bytes`), the working set
/// being the usage less the inactive page cache the kernel reclaims first (`inactive_file` of
/// `memory.stat`, as the kubelet counts it). `None` where no cgroup has a limit. `cgroups` is
/// /proc/self/cgroup, `mountinfo` /proc/self/mountinfo (where the hierarchies are mounted).
pub fn cgroup_available(cgroups: &str, mountinfo: &str) -> Option<u64> {
    let mut least: Option<u64> = None;
    for line in cgroups.lines() {
        let mut parts = line.splitn(3, ':');
        let (Some(_), Some(controllers), Some(path)) = (parts.next(), parts.next(), parts.next())
        else {
            continue;
        };
        let v2 = controllers.is_empty();
        if !v2 && !controllers.split(',').any(|c| c == "memory") {
            continue;
        }
        let Some((root, mount)) = cgroup_mount(mountinfo, v2) else {
            continue;
        };
        // The cgroup's path is from the hierarchy's root; the mount may show a part of it.
        let rel = path
            .strip_prefix(root)
            .unwrap_or(if root == "/" { path } else { "" });
        let mount = Path::new(mount);
        let mut dir = mount.join(rel.trim_start_matches('/'));
        loop {
            if let Some(free) = cgroup_free(&dir, v2) {
                least = Some(least.map_or(free, |l| l.min(free)));
            }
            if dir == mount || !dir.pop() || !dir.starts_with(mount) {
                break;
            }
        }
    }
    least
}

/// The root and mount point of the cgroup v2 hierarchy (`v2`) or v1's memory hierarchy.
fn cgroup_mount(mountinfo: &str, v2: bool) -> Option<(&str, &str)> {
    mountinfo.lines().find_map(|l| {
        let (mount, fs) = l.split_once(" - ")?;
        let mut f = fs.split_whitespace();
        let (fstype, _source, options) = (f.next()?, f.next()?, f.next().unwrap_or(""));
        let ours = if v2 {
            fstype == "cgroup2"
        } else {
            fstype == "cgroup" && options.split(',').any(|o| o == "memory")
        };
        let mut m = mount.split_whitespace();
        let (root, point) = (m.nth(3)?, m.next()?);
        ours.then_some((root, point))
    })
}

/// `limit - working set` of one cgroup directory; `None` without a limit there.
fn cgroup_free(dir: &Path, v2: bool) -> Option<u64> {
    let read = |f: &str| std::fs::read_to_string(dir.join(f)).ok();
    let number = |f: &str| read(f)?.trim().parse::<u64>().ok();
    let (limit, usage, inactive) = if v2 {
        (
            number("memory.max")?,
            number("memory.current")?,
            "inactive_file",
        )
    } else {
        (
            number("memory.limit_in_bytes")?,
            number("memory.usage_in_bytes")?,
            "total_inactive_file",
        )
    };
    // v1 says "no limit" with a huge page-aligned number (2^63 - 4096).
    if limit >= 1 << 62 {
        return None;
    }
    let cache = read("memory.stat")
        .and_then(|s| {
            s.lines().find_map(|l| {
                let (k, v) = l.split_once(' ')?;
                (k == inactive)
                    .then(|| v.trim().parse::<u64>().ok())
                    .flatten()
            })
        })
        .unwrap_or(0);
    Some(limit.saturating_sub(usage.saturating_sub(cache)))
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
/// Units of one hidden layer (a GRU's state included): 65,536 square is already 4.3 billion
/// weights (69 GB with gradients and Adam's moments); the memory estimate below then holds
/// every network to what the machine has.
pub const MAX_HIDDEN: usize = 65_536;

/// Weights and biases of a fully connected network through `layers` (input, hidden layers,
/// output).
pub fn mlp_params(layers: &[usize]) -> u64 {
    layers.windows(2).fold(0u64, |n, w| {
        n.saturating_add((w[0] as u64).saturating_mul(w[1] as u64 + 1))
    })
}

/// Weights and biases of a GRU of `hidden` units over `input` inputs (three gates, each with
/// input and recurrent weights and two biases).
pub fn gru_params(input: usize, hidden: usize) -> u64 {
    let (i, h) = (input as u64, hidden as u64);
    i.saturating_add(h)
        .saturating_add(2)
        .saturating_mul(h)
        .saturating_mul(3)
}

/// Every width of `hidden` in `1..=MAX_HIDDEN`, or the refusal naming `name`.
pub fn hidden(name: &str, hidden: &[usize]) -> Result<(), JobError> {
    if hidden.is_empty() {
        return Err(JobError::refused(format!(
            "{name} needs at least one layer"
        )));
    }
    for &h in hidden {
        range(name, h, 1, MAX_HIDDEN)?;
    }
    Ok(())
}

/// The network of a `train_bc` job: its sizes in range, and what training it holds against
/// `m`. The data's observation and action widths are not known before the job reads its file;
/// the hidden layers, which dominate, are.
pub fn bc_network(c: &crate::learn::bc::BcConfig, m: &Machine) -> Result<(), JobError> {
    use crate::learn::bc::BcArch;
    let (params, units, rows, sizes) = match c.arch {
        BcArch::Mlp => {
            hidden("hidden", &c.hidden)?;
            let layers: Vec<usize> = [1].iter().chain(&c.hidden).chain(&[1]).copied().collect();
            let units = c.hidden.iter().map(|&h| h as u64).sum::<u64>();
            let rows = c.batch.saturating_mul(c.window) as u64;
            (
                mlp_params(&layers),
                units,
                rows,
                format!("hidden {:?}", c.hidden),
            )
        }
        BcArch::Gru => {
            hidden("gru_hidden", &[c.gru_hidden])?;
            let rows = c.batch.saturating_mul(c.window.saturating_add(c.burn_in)) as u64;
            let params = gru_params(1, c.gru_hidden).saturating_add(mlp_params(&[c.gru_hidden, 1]));
            (
                params,
                4 * c.gru_hidden as u64,
                rows,
                format!("gru_hidden {}", c.gru_hidden),
            )
        }
    };
    Estimate::networks(params, rows, units).fits(&format!("train_bc's network ({sizes})"), m)
}

/// PPO's actor and critic through `hidden` over `obs` observations and `act` actions.
pub fn ppo_networks(
    hidden_sizes: &[usize],
    obs: usize,
    act: usize,
    batch: usize,
    m: &Machine,
) -> Result<(), JobError> {
    hidden("hidden", hidden_sizes)?;
    let net = |out: usize| {
        let layers: Vec<usize> = [obs]
            .iter()
            .chain(hidden_sizes)
            .chain(&[out])
            .copied()
            .collect();
        mlp_params(&layers)
    };
    let units = 2 * hidden_sizes.iter().map(|&h| h as u64).sum::<u64>();
    Estimate::networks(net(act).saturating_add(net(1)), batch as u64, units).fits(
        &format!("train_ppo's networks (hidden {hidden_sizes:?})"),
        m,
    )
}

/// SAC's actor, two critics and their two targets through `hidden`.
pub fn sac_networks(
    hidden_sizes: &[usize],
    obs: usize,
    act: usize,
    batch: usize,
    m: &Machine,
) -> Result<(), JobError> {
    hidden("hidden", hidden_sizes)?;
    let net = |input: usize, out: usize| {
        let layers: Vec<usize> = [input]
            .iter()
            .chain(hidden_sizes)
            .chain(&[out])
            .copied()
            .collect();
        mlp_params(&layers)
    };
    let params = net(obs, 2 * act).saturating_add(net(obs + act, 1).saturating_mul(4));
    let units = 5 * hidden_sizes.iter().map(|&h| h as u64).sum::<u64>();
    Estimate::networks(params, batch as u64, units).fits(
        &format!("train_sac's networks (hidden {hidden_sizes:?})"),
        m,
    )
}

/// A parameter in `lo..=hi`, or the refusal naming it and its range.
pub fn range(name: &str, v: usize, lo: usize, hi: usize) -> Result<(), JobError> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(JobError::refused(format!(
            "{name} must be {lo} to {hi}, got {v}"
        )))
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

    /// Training networks of `params` f32 parameters in all: each with its gradient and Adam's
    /// two moments (16 bytes a parameter), the activations of `rows` rows through `units`
    /// units of every layer (kept for the backward pass, with their gradients: 3 x 4 bytes),
    /// and the checkpoint written (twice while one replaces the other).
    pub fn networks(params: u64, rows: u64, units: u64) -> Estimate {
        Estimate {
            memory: params
                .saturating_mul(16)
                .saturating_add(rows.saturating_mul(units).saturating_mul(12)),
            disk: params.saturating_mul(8),
        }
    }

    /// Refuses what does not fit in this machine's free memory and disk shares.
    pub fn fits(self, what: &str, m: &Machine) -> Result<(), JobError> {
        let gb = |b: u64| b as f64 / 1e9;
        let mem = (m.mem_available as f64 * MEMORY_SHARE) as u64;
        if self.memory > mem {
            return Err(JobError::refused(format!(
                "{what} would hold about {:.1} GB in memory; {} {:.1} GB free and a job may plan {:.0}% of it",
                gb(self.memory),
                if m.mem_cgroup {
                    "the server's memory cgroup has"
                } else {
                    "this machine has"
                },
                gb(m.mem_available),
                100.0 * MEMORY_SHARE
            )));
        }
        let disk = (m.disk_free as f64 * DISK_SHARE) as u64;
        if self.disk > disk {
            return Err(JobError::refused(format!(
                "{what} would write about {:.1} GB; the data dir's disk has {:.1} GB free and a job may plan {:.0}% of it",
                gb(self.disk),
                gb(m.disk_free),
                100.0 * DISK_SHARE
            )));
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
        assert_eq!(
            e.to_string(),
            "episodes must be 2 to 1000000, got 10000000000000"
        );
    }

    #[test]
    fn estimates_against_a_small_machine() {
        let m = Machine {
            mem_available: 24_000_000_000,
            mem_cgroup: false,
            disk_free: 29_000_000_000,
            cores: 2,
        };
        // The 100,000 Pusher pairs: ~20 GB of JSON, ~26 GB in memory.
        let e = Estimate::pairs(EnvId::PusherV5, 100_000, true);
        assert_eq!(e.disk, 20_000_000_000 + 200_000 * 404_000);
        let err = e
            .fits("generate_pairs of 100000 pairs", &m)
            .unwrap_err()
            .to_string();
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
            .unwrap_err()
            .to_string();
        assert!(err.contains("write about"), "{err}");
        // 100 billion PPO envs: refused by memory long before they are built.
        assert!(
            Estimate::ppo(100_000_000_000, 348, 17)
                .fits("ppo", &m)
                .is_err()
        );
        assert!(Estimate::ppo(8, 348, 17).fits("ppo", &m).is_ok());
    }

    /// Issue 31: a `hidden [1000000, 1000000]` network is estimated (and refused), not only
    /// the data a job holds.
    #[test]
    fn networks_are_estimated_from_their_sizes() {
        assert_eq!(mlp_params(&[3, 4, 2]), 3 * 5 + 4 * 3);
        assert_eq!(gru_params(3, 4), 3 * (3 + 4 + 2) * 4);
        let m = Machine {
            mem_available: 24_000_000_000,
            mem_cgroup: false,
            disk_free: 29_000_000_000,
            cores: 2,
        };
        let huge = Estimate::networks(mlp_params(&[23, 1_000_000, 1_000_000, 7]), 64, 2_000_000);
        let e = huge.fits("train_bc's network", &m).unwrap_err().to_string();
        assert!(e.contains("about 16002.0 GB in memory"), "{e}");
        let usual = Estimate::networks(mlp_params(&[23, 256, 256, 7]), 2048, 512);
        assert!(usual.fits("train_bc's network", &m).is_ok());
        assert_eq!(
            hidden("hidden", &[256, 1_000_000]).unwrap_err().to_string(),
            "hidden must be 1 to 65536, got 1000000"
        );
        assert!(hidden("hidden", &[]).is_err());
    }

    /// A process in a limited cgroup: the least `limit - (usage - inactive cache)` of its
    /// cgroup and their ancestors, for cgroup v2 and v1's memory hierarchy.
    #[test]
    fn cgroup_limits_are_read_for_v2_and_v1() {
        let root = tempfile::tempdir().unwrap();
        let write = |rel: &str, text: &str| {
            let p = root.path().join(rel);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, text).unwrap();
        };
        let r = root.path().display();
        // v2: the parent allows 4 GB (3 used), the process's own cgroup 2 GB (0.5 used, 0.1
        // of it inactive cache): the parent's 1 GB is what is left.
        write("v2/a/memory.max", "4000000000\n");
        write("v2/a/memory.current", "3000000000\n");
        write("v2/a/b/memory.max", "2000000000\n");
        write("v2/a/b/memory.current", "500000000\n");
        write("v2/a/b/memory.stat", "anon 1\ninactive_file 100000000\n");
        write("v2/a/b/c/memory.max", "max\n");
        write("v2/a/b/c/memory.current", "1\n");
        let mountinfo = format!(
            "24 1 0:22 / {r}/v2 rw,nosuid - cgroup2 cgroup2 rw\n30 1 0:23 / {r}/v1 rw - cgroup cgroup rw,memory\n"
        );
        assert_eq!(
            cgroup_available("0::/a/b/c\n", &mountinfo),
            Some(1_000_000_000)
        );
        write("v2/a/memory.max", "max\n");
        assert_eq!(
            cgroup_available("0::/a/b/c\n", &mountinfo),
            Some(1_600_000_000)
        );
        // v1: the memory controller's line; "no limit" is v1's huge number.
        write("v1/x/memory.limit_in_bytes", "805306368\n");
        write("v1/x/memory.usage_in_bytes", "105306368\n");
        write("v1/memory.limit_in_bytes", "9223372036854771712\n");
        write("v1/memory.usage_in_bytes", "5\n");
        assert_eq!(
            cgroup_available("4:memory:/x\n2:cpu:/x\n", &mountinfo),
            Some(700_000_000)
        );
        // Both at once: the least; neither limited: none.
        assert_eq!(
            cgroup_available("4:memory:/x\n0::/a/b/c\n", &mountinfo),
            Some(700_000_000)
        );
        assert_eq!(cgroup_available("0::/\n", &mountinfo), None);
        assert_eq!(cgroup_available("", &mountinfo), None);
    }

    #[test]
    fn this_machine_reads() {
        let m = Machine::read(Path::new("."));
        assert!(m.mem_available > 0 && m.disk_free > 0 && m.cores >= 1);
    }
}
