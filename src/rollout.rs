//! Rolling out episodes: an env, a policy and a seed in, trajectories out.
//!
//! Episode `i` of a run with seed `S` resets with seed `S + i` (or `S + i / group` when
//! episodes come in groups that share a start state), and a sampling policy draws from its own
//! generator seeded from `S + i`, so every episode depends on its index alone: the output is the
//! same whatever the number of threads.
//!
//! A checkpoint policy that samples draws `mean + temperature * std * N(0, 1)` at every step
//! (the paper's pairs), or, in a branch pair (`branch: Some(W)`), acts with its mean except for
//! `W` consecutive steps at a start drawn per group: both episodes of a pair then share the
//! prefix, differ only through their noise in the window, and continue deterministically, so
//! the return difference is caused by the window's actions alone. The start is uniform over the
//! steps the deterministic episode reaches (drawn again where a first draw fell past its end),
//! so no pair is two copies of one episode. A categorical checkpoint
//! (discrete actions) samples from its softmax at the temperature, one uniform draw per step,
//! and acts with its most likely action where a Gaussian one would act with its mean.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use rayon::prelude::*;

use crate::data::trajectory::{Actions, Trajectory, TrajectoryError, TrajectoryWriter};
use crate::policy::{AnyPolicy, CategoricalMlp, Policy, PolicyError, PolicyRef, perturb};
use crate::sim::rng::NpRandom;
use crate::sim::{Action, ActionSpace, Env, EnvId, EnvSpec, SimError};

/// Which policy chooses the actions.
#[derive(Clone, Debug, PartialEq)]
pub enum PolicyChoice {
    /// Uniform over the action space (for Discrete(n): uniform over 0..n).
    Random,
    /// All-zero actions (action 0 for a discrete space).
    Zero,
    /// A trained policy checkpoint.
    Checkpoint(PathBuf),
}

impl FromStr for PolicyChoice {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s {
            "random" => PolicyChoice::Random,
            "zero" => PolicyChoice::Zero,
            path => PolicyChoice::Checkpoint(PathBuf::from(path)),
        })
    }
}

impl PolicyChoice {
    fn name(&self) -> String {
        self.to_string()
    }
}

impl std::fmt::Display for PolicyChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PolicyChoice::Random => f.write_str("random"),
            PolicyChoice::Zero => f.write_str("zero"),
            PolicyChoice::Checkpoint(p) => write!(f, "{}", p.display()),
        }
    }
}

/// As its name: `random`, `zero` or a checkpoint path (job parameters, stored specs).
impl serde::Serialize for PolicyChoice {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for PolicyChoice {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        Ok(s.parse()
            .unwrap_or_else(|e: std::convert::Infallible| match e {}))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("policy {path:?} was trained for {policy} (with its observation layout), not {env}")]
    PolicyEnv {
        path: PathBuf,
        policy: EnvId,
        env: EnvId,
    },
    #[error(
        "policy {path:?} takes {obs} observation entries and gives {act} actions; this model's rollouts have {env_obs} (qpos, qvel) and {env_act} actuators"
    )]
    PolicySizes {
        path: PathBuf,
        obs: usize,
        act: usize,
        env_obs: usize,
        env_act: usize,
    },
    #[error("--temperature must be a finite number >= 0, got {0}")]
    Temperature(f32),
    #[error("--group must be at least 1")]
    Group,
    #[error("--episodes must be at least 1")]
    NoEpisodes,
    #[error(
        "--branch {window}: a branch window needs a sampling checkpoint policy (not --deterministic) and 1..={max_steps} steps"
    )]
    Branch { window: usize, max_steps: usize },
    #[error(
        "--branch-before-end places a branch pair's window: it needs branch pairs (not --whole-episode)"
    )]
    BeforeEnd,
    #[error("cannot start {0} worker threads: {1}")]
    Threads(usize, String),
}

/// A policy ready to act in one episode.
enum Actor<'a> {
    Random(NpRandom),
    Zero,
    Net {
        net: &'a Policy,
        state: Vec<f32>,
        rng: NpRandom,
        temperature: f32,
        /// The policy's log-std, for drawing the noise here (`perturb`, as `act` would).
        log_std: Vec<f32>,
        /// Steps `[start, end)` that sample; the mean elsewhere.
        window: [usize; 2],
        /// The env's control-cost weight, and the noise's own cost so far.
        ctrl_weight: f64,
        noise_cost: f64,
    },
    /// A categorical checkpoint: samples in `window` (as a Gaussian one does), its most likely
    /// action elsewhere.
    Categorical {
        net: &'a CategoricalMlp,
        rng: NpRandom,
        temperature: f32,
        window: [usize; 2],
    },
}

impl Actor<'_> {
    fn act(
        &mut self,
        space: &ActionSpace,
        obs: &[f64],
        step: usize,
    ) -> Result<OwnedAction, RolloutError> {
        if let Actor::Net {
            net,
            state,
            rng,
            temperature,
            log_std,
            window,
            ctrl_weight,
            noise_cost,
        } = self
        {
            // The mean (advancing a recurrent state once), then the noise drawn exactly as
            // `Policy::act` draws it, so whole-episode sampling is unchanged.
            let mean = net.act(obs, state, *temperature, true, rng)?;
            if !(window[0] <= step && step < window[1]) {
                return Ok(OwnedAction::Box(mean));
            }
            let a = perturb(&mean, log_std, *temperature, rng);
            *noise_cost += *ctrl_weight
                * a.iter()
                    .zip(&mean)
                    .map(|(x, m)| ((x - m) as f64).powi(2))
                    .sum::<f64>();
            return Ok(OwnedAction::Box(a));
        }
        if let Actor::Categorical {
            net,
            rng,
            temperature,
            window,
        } = self
        {
            let greedy = !(window[0] <= step && step < window[1]);
            return Ok(OwnedAction::Discrete(net.act(
                obs,
                *temperature,
                greedy,
                rng,
            )?));
        }
        Ok(match (self, space) {
            (Actor::Random(rng), ActionSpace::Box { low, high }) => OwnedAction::Box(
                low.iter()
                    .zip(high)
                    .map(|(&l, &h)| rng.uniform(l as f64, h as f64) as f32)
                    .collect(),
            ),
            (Actor::Random(rng), ActionSpace::Discrete(n)) => {
                OwnedAction::Discrete(((rng.next_f64() * *n as f64) as u32).min(n - 1))
            }
            (Actor::Zero, ActionSpace::Box { low, .. }) => OwnedAction::Box(vec![0.0; low.len()]),
            (Actor::Zero, ActionSpace::Discrete(_)) => OwnedAction::Discrete(0),
            (Actor::Net { .. } | Actor::Categorical { .. }, _) => unreachable!("handled above"),
        })
    }
}

enum OwnedAction {
    Box(Vec<f32>),
    Discrete(u32),
}

/// SplitMix64: the policy's seed from the episode's, so the two streams differ.
pub fn policy_seed(episode_seed: u64) -> u64 {
    let mut z = episode_seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Runs one episode from `reset(seed)` until it terminates or is truncated.
///
/// A branch episode whose start was drawn past the end of the deterministic episode (a
/// Humanoid that falls first) would be that episode, its twin too: such a pair is a tie that
/// says nothing. So the start is then drawn again over the steps the deterministic episode has
/// (`branch_redraw` with its length), and the episode run again. The prefix is deterministic,
/// so both episodes of a group end there alike and redraw the same window, and an env that never
/// ends early (Pusher) keeps its first draw.
/// `placed`: the group's window where `branch_before_end` placed it (`group_window`).
fn run_episode(
    env: &mut dyn Env,
    config: &RolloutConfig,
    net: Option<PolicyRef<'_>>,
    index: usize,
    placed: Option<[usize; 2]>,
) -> Result<Trajectory, RolloutError> {
    let seed = config.seed.wrapping_add((index / config.group) as u64);
    let window = match (config.deterministic, config.branch, placed) {
        (true, _, _) => [0, 0],
        (false, None, _) => [0, usize::MAX],
        (false, Some(_), Some(p)) => p,
        (false, Some(w), None) => branch_window(seed, w, env.max_episode_steps()),
    };
    let t = run_episode_in(env, config, net, index, window)?;
    match config.branch {
        Some(w) if !config.deterministic && t.len() <= window[0] && t.noise_window.is_some() => {
            run_episode_in(env, config, net, index, branch_redraw(seed, w, t.len()))
        }
        _ => Ok(t),
    }
}

/// Group `g`'s branch window under `branch_before_end` (`k`), from its deterministic episode:
/// among that episode's last `k` steps where it ends early, as without `k` where it does not.
/// Run once per group, not per episode.
fn group_window(
    env: &mut dyn Env,
    config: &RolloutConfig,
    net: Option<PolicyRef<'_>>,
    g: usize,
    w: usize,
    k: usize,
) -> Result<[usize; 2], RolloutError> {
    let seed = config.seed.wrapping_add(g as u64);
    let det = run_episode_in(env, config, net, g * config.group, [0, 0])?;
    Ok(if det.terminated {
        branch_before_end(seed, w, k, det.len())
    } else {
        branch_window(seed, w, env.max_episode_steps())
    })
}

/// One episode with the given noise window (`[0, 0]`: deterministic; `[0, MAX]`: every step
/// samples).
fn run_episode_in(
    env: &mut dyn Env,
    config: &RolloutConfig,
    net: Option<PolicyRef<'_>>,
    index: usize,
    window: [usize; 2],
) -> Result<Trajectory, RolloutError> {
    run_episode_from(env, config, net, index, window, None, None)
}

/// A point of a group's reference episode to branch from: the env after `step` steps (its
/// snapshot) and the actor's recurrent state then.
struct Branch {
    step: usize,
    env: Box<dyn Env>,
    state: Vec<f32>,
}

/// Steps between the [`Branch`] points kept of a reference episode (a twin re-simulates at
/// most this many of the prefix steps its window start has).
const BRANCH_EVERY: usize = 32;

/// Where a reference episode keeps its branch points, and the step it stops at (before
/// acting there; `usize::MAX`: it runs to its end).
struct Record<'r> {
    points: &'r mut Vec<Branch>,
    stop_at: usize,
}

/// [`run_episode_in`], from a branch point of `reference` (`env` is then that point's
/// snapshot: the steps before it are `reference`'s, which the mean actions made alike for
/// every episode of the group), and keeping branch points (`record`).
fn run_episode_from(
    env: &mut dyn Env,
    config: &RolloutConfig,
    net: Option<PolicyRef<'_>>,
    index: usize,
    window: [usize; 2],
    from: Option<(&Branch, &Trajectory)>,
    mut record: Option<Record<'_>>,
) -> Result<Trajectory, RolloutError> {
    let (spec, policy) = (&config.spec, &config.policy);
    // Episodes of one group share the start state; every episode has its own policy noise.
    let seed = config.seed.wrapping_add((index / config.group) as u64);
    let s = policy_seed(config.seed.wrapping_add(index as u64));
    let (mut actor, pseed, temperature) = match (policy, net) {
        (PolicyChoice::Random, _) => (Actor::Random(NpRandom::from_seed(s)), Some(s), None),
        (PolicyChoice::Zero, _) => (Actor::Zero, None, None),
        (PolicyChoice::Checkpoint(_), Some(net)) => (
            match net {
                PolicyRef::Gaussian(net) => Actor::Net {
                    net,
                    state: net.initial_state(),
                    rng: NpRandom::from_seed(s),
                    temperature: config.temperature,
                    log_std: net.log_std().to_vec1().map_err(PolicyError::from)?,
                    window,
                    ctrl_weight: env.ctrl_cost_weight(),
                    noise_cost: 0.0,
                },
                PolicyRef::Categorical(net) => Actor::Categorical {
                    net,
                    rng: NpRandom::from_seed(s),
                    temperature: config.temperature,
                    window,
                },
            },
            (!config.deterministic).then_some(s),
            Some(if config.deterministic {
                0.0
            } else {
                config.temperature
            }),
        ),
        (PolicyChoice::Checkpoint(p), None) => {
            unreachable!(
                "checkpoint {} is loaded before the workers start",
                p.display()
            )
        }
    };
    let space = env.action_space();
    let (s0, mut observations, mut qpos, mut qvel, mut rewards, mut terms);
    let (mut box_actions, mut discrete_actions) = (Vec::new(), Vec::new());
    let mut steps;
    match from {
        None => {
            let obs0 = env.reset(seed);
            s0 = env.state();
            observations = vec![obs0];
            qpos = vec![s0.qpos.clone()];
            qvel = vec![s0.qvel.clone()];
            rewards = Vec::new();
            terms = vec![Vec::new(); env.reward_terms().len()];
            steps = 0;
        }
        Some((point, r)) => {
            let k = point.step;
            s0 = crate::sim::PhysicsState {
                qpos: r.qpos0.clone(),
                qvel: r.qvel0.clone(),
            };
            observations = r.observations[..=k].to_vec();
            qpos = r.qpos[..=k].to_vec();
            qvel = r.qvel[..=k].to_vec();
            rewards = r.rewards[..k.min(r.rewards.len())].to_vec();
            // In the env's order of its terms, as the steps push them (the record's map is
            // sorted by name).
            terms = env
                .reward_terms()
                .iter()
                .map(|n| r.reward_terms[*n][..k].to_vec())
                .collect();
            match &r.actions {
                Actions::Box(a) => box_actions = a[..k].to_vec(),
                Actions::Discrete(a) => discrete_actions = a[..k].to_vec(),
            }
            if let Actor::Net { state, .. } = &mut actor {
                state.clone_from(&point.state);
            }
            steps = k;
        }
    }
    let (terminated, truncated) = loop {
        if let Some(rec) = record.as_mut()
            && (steps % BRANCH_EVERY == 0 || steps == rec.stop_at)
        {
            rec.points.push(Branch {
                step: steps,
                env: env.snapshot(),
                state: match &actor {
                    Actor::Net { state, .. } => state.clone(),
                    _ => Vec::new(),
                },
            });
        }
        if record.as_ref().is_some_and(|r| steps == r.stop_at) {
            // A reference stopped at its branch point: neither terminated nor truncated.
            break (false, false);
        }
        let obs = observations.last().expect("at least the reset observation");
        let step = match actor.act(&space, obs, steps)? {
            OwnedAction::Box(a) => {
                let step = env.step(Action::Box(&a))?;
                box_actions.push(a);
                step
            }
            OwnedAction::Discrete(a) => {
                let step = env.step(Action::Discrete(a))?;
                discrete_actions.push(a);
                step
            }
        };
        let s = env.state();
        qpos.push(s.qpos);
        qvel.push(s.qvel);
        observations.push(step.obs);
        steps += 1;
        if env.has_reward() {
            rewards.push(step.reward);
        }
        for (column, v) in terms.iter_mut().zip(step.terms) {
            column.push(v);
        }
        if step.terminated || step.truncated {
            break (step.terminated, step.truncated);
        }
    };
    let actions = match space {
        ActionSpace::Box { .. } => Actions::Box(box_actions),
        ActionSpace::Discrete(_) => Actions::Discrete(discrete_actions),
    };
    let clamp = |w: &[usize; 2]| [w[0].min(steps), w[1].min(steps)];
    let (noise_window, noise_cost) = match &actor {
        Actor::Net {
            window, noise_cost, ..
        } if !config.deterministic => (config.branch.map(|_| clamp(window)), Some(*noise_cost)),
        // A discrete action has no control cost, nor has its noise.
        Actor::Categorical { window, .. } if !config.deterministic => {
            (config.branch.map(|_| clamp(window)), Some(0.0))
        }
        _ => (None, None),
    };
    Ok(Trajectory {
        env_id: env.id(),
        obs_layout: (spec.id == EnvId::HumanoidV5).then_some(spec.humanoid_obs),
        seed,
        policy: policy.name(),
        policy_seed: pseed,
        temperature,
        qpos0: s0.qpos,
        qvel0: s0.qvel,
        observations,
        actions,
        rewards,
        reward_terms: env
            .reward_terms()
            .iter()
            .map(|n| n.to_string())
            .zip(terms)
            .collect::<BTreeMap<_, _>>(),
        terminated,
        truncated,
        qpos,
        qvel,
        noise_window,
        noise_cost,
    })
}

/// The episodes `first..end` of branch group `g` (window `w` steps): the group's reference
/// episode (its mean actions, which every episode of the group takes before its window) is
/// simulated once, keeping a snapshot every [`BRANCH_EVERY`] steps, and each episode goes on
/// from the last snapshot at or before its window's start instead of re-simulating the prefix
/// from reset. The output is what [`run_episode`] gives, bit for bit (a snapshot is the whole
/// `mjData`): the reference stops at the window's start, or, under `branch_before_end`, runs
/// to its end, which places the window ([`group_window`]); a reference that ended before the
/// window's start redraws it within its length, as [`run_episode`] does.
fn run_group_branched(
    env: &mut dyn Env,
    config: &RolloutConfig,
    net: Option<PolicyRef<'_>>,
    g: usize,
    w: usize,
    end: usize,
) -> Result<Vec<Trajectory>, RolloutError> {
    let seed = config.seed.wrapping_add(g as u64);
    let first = g * config.group;
    let mut points = Vec::new();
    let (window, reference) = match config.branch_before_end {
        Some(k) => {
            let rec = Record {
                points: &mut points,
                stop_at: usize::MAX,
            };
            let r = run_episode_from(env, config, net, first, [0, 0], None, Some(rec))?;
            let window = if r.terminated {
                branch_before_end(seed, w, k, r.len())
            } else {
                branch_window(seed, w, env.max_episode_steps())
            };
            (window, r)
        }
        None => {
            let drawn = branch_window(seed, w, env.max_episode_steps());
            let rec = Record {
                points: &mut points,
                stop_at: drawn[0],
            };
            let r = run_episode_from(env, config, net, first, [0, 0], None, Some(rec))?;
            let ended = r.terminated || r.truncated;
            (
                if ended {
                    branch_redraw(seed, w, r.len())
                } else {
                    drawn
                },
                r,
            )
        }
    };
    let point = points
        .iter()
        .rev()
        .find(|p| p.step <= window[0])
        .expect("a reference keeps its first state");
    (first..(first + config.group).min(end))
        .map(|i| {
            let mut e = point.env.snapshot();
            run_episode_from(
                e.as_mut(),
                config,
                net,
                i,
                window,
                Some((point, &reference)),
                None,
            )
        })
        .collect()
}

#[derive(Clone, Debug)]
pub struct RolloutConfig {
    pub spec: EnvSpec,
    pub policy: PolicyChoice,
    pub episodes: usize,
    pub seed: u64,
    /// Worker threads; `None` uses every core.
    pub threads: Option<usize>,
    /// Scales a checkpoint policy's action std (the paper: 1.25 Pusher, 0.33 Humanoid).
    pub temperature: f32,
    /// A checkpoint policy acts with its mean.
    pub deterministic: bool,
    /// Consecutive episodes that share a start state (2 makes preference pairs): episode `i`
    /// resets with `seed + i / group`; its policy noise is seeded by `seed + i` either way.
    pub group: usize,
    /// Branch pairs: a sampling checkpoint policy samples only in a window of this many steps
    /// (its start drawn per group, the same for the group's episodes) and acts with its mean
    /// elsewhere. `None`: every step samples.
    pub branch: Option<usize>,
    /// Branch pairs at the base's failures: where the deterministic episode from the group's
    /// start ends early (terminates: a Humanoid falls), the window's start is drawn from its
    /// last `K` steps, so the pair shows what the noise there does to the fall; an episode that
    /// runs to the time limit draws over the whole episode as without it. Costs one
    /// deterministic episode more per group. `None`: the start is uniform.
    pub branch_before_end: Option<usize>,
}

/// The branch window `rollout --group 2` uses unless told otherwise: one sampled step, the
/// rest the policy's mean, so a pair's return difference is the effect of one action.
pub const DEFAULT_BRANCH_WINDOW: usize = 1;

/// The pair kind for people: branch pairs whose difference shows in the video (docs/results.md,
/// "Pairs a person can judge"). A one-step branch changes one action in a hundred or more,
/// which nobody watching can see; here the noise lasts long enough for its effect to show, and
/// the pair is shown as a clip of the window and a tail after it (`pairs add --branch-clip`),
/// where the effect plays out. Humanoid's window lies before the base's falls, so a clip shows
/// one twin fall and the other stay up (or fall later). `rollout --visible` rolls them out.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct VisibleBranch {
    /// Sampled steps (`RolloutConfig::branch`).
    pub window: usize,
    /// Steps shown after the window.
    pub tail: usize,
    /// `RolloutConfig::branch_before_end`.
    pub before_end: Option<usize>,
}

impl VisibleBranch {
    /// Each env's, chosen by measurement (docs/results.md): Pusher's a tenth of its 100-step
    /// episode of noise and a second after it; Humanoid's the failure pairs' (20 steps among the
    /// 60 before a fall, a 100-step clip: 1.5 s); CartPole's 10 of noise and 2 s after.
    pub fn for_env(env: EnvId) -> VisibleBranch {
        match env {
            EnvId::PusherV5 => VisibleBranch {
                window: 10,
                tail: 20,
                before_end: None,
            },
            EnvId::HumanoidV5 => VisibleBranch {
                window: 20,
                tail: 80,
                before_end: Some(60),
            },
            EnvId::CartPoleV1 => VisibleBranch {
                window: 10,
                tail: 100,
                before_end: Some(60),
            },
            EnvId::Model(_) => VisibleBranch {
                window: 20,
                tail: 40,
                before_end: None,
            },
        }
    }

    /// The clip's steps: the window and its tail (`pairs add --segment`'s, from the branch).
    pub fn clip_steps(self) -> usize {
        self.window + self.tail
    }
}

/// The noise window of a branch group: `w` steps from a start uniform in `0..=max_steps - w`,
/// drawn from the group's reset seed (so both episodes of a pair share it). `run_episode`
/// draws again with the deterministic episode's length where that one ended before the start.
pub fn branch_window(reset_seed: u64, w: usize, max_steps: usize) -> [usize; 2] {
    window_from(branch_rng(reset_seed).next_f64(), w, max_steps)
}

/// The window drawn again over the `len` steps of a deterministic episode that ended before
/// the first draw's start: from the generator's second value, independent of the first (which,
/// reused, would put every redrawn start in the episode's later part), so the start is uniform
/// over the steps the episode reaches.
pub fn branch_redraw(reset_seed: u64, w: usize, len: usize) -> [usize; 2] {
    let mut rng = branch_rng(reset_seed);
    rng.next_f64();
    window_from(rng.next_f64(), w, len)
}

/// The window of a branch group whose deterministic episode ended early after `len` steps:
/// `w` steps, ending within its last `k` steps (`k` at least `w`; the whole episode where it
/// is shorter than `k`), from the group's first draw.
pub fn branch_before_end(reset_seed: u64, w: usize, k: usize, len: usize) -> [usize; 2] {
    let span = k.max(w).min(len);
    let [s, e] = window_from(branch_rng(reset_seed).next_f64(), w, span);
    let off = len - span;
    [s + off, e + off]
}

fn branch_rng(reset_seed: u64) -> NpRandom {
    NpRandom::from_seed(policy_seed(reset_seed ^ 0x6272_616e_6368)) // "branch"
}

/// `w` steps from `floor(u * (max_steps - w + 1))`, `u` uniform in [0, 1).
fn window_from(u: f64, w: usize, max_steps: usize) -> [usize; 2] {
    let last = max_steps.saturating_sub(w);
    let start = ((u * (last + 1) as f64) as usize).min(last);
    [start, start + w]
}

/// What a rollout run produced.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RolloutSummary {
    pub episodes: usize,
    pub steps: usize,
    pub mean_return: f64,
    pub std_return: f64,
    pub min_return: f64,
    pub max_return: f64,
    pub mean_length: f64,
    pub terminated: usize,
    pub truncated: usize,
}

impl RolloutSummary {
    fn add(&mut self, t: &Trajectory, returns: &mut Vec<f64>) {
        self.episodes += 1;
        self.steps += t.len();
        self.terminated += t.terminated as usize;
        self.truncated += t.truncated as usize;
        // A registered model's trajectories have no return: the summary's are then NaN.
        returns.extend(t.episode_return());
    }

    fn finish(mut self, returns: &[f64]) -> Self {
        if returns.is_empty() {
            self.mean_length = self.steps as f64 / self.episodes.max(1) as f64;
            (self.mean_return, self.std_return) = (f64::NAN, f64::NAN);
            (self.min_return, self.max_return) = (f64::NAN, f64::NAN);
            return self;
        }
        let n = returns.len().max(1) as f64;
        self.mean_return = returns.iter().sum::<f64>() / n;
        self.std_return = (returns
            .iter()
            .map(|r| (r - self.mean_return).powi(2))
            .sum::<f64>()
            / n)
            .sqrt();
        self.min_return = returns.iter().copied().fold(f64::INFINITY, f64::min);
        self.max_return = returns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        self.mean_length = self.steps as f64 / n;
        self
    }
}

/// Runs `config.episodes` episodes in parallel and hands them to `sink` in episode order.
/// Episodes are produced in chunks, so memory stays bounded however many are asked for.
pub fn rollout(
    config: &RolloutConfig,
    sink: impl FnMut(&Trajectory) -> Result<(), RolloutError>,
) -> Result<RolloutSummary, RolloutError> {
    let net = match &config.policy {
        PolicyChoice::Checkpoint(p) => {
            let net = AnyPolicy::load(p)?;
            if net.spec() != config.spec {
                return Err(RolloutError::PolicyEnv {
                    path: p.clone(),
                    policy: net.config().env_id,
                    env: config.spec.id,
                });
            }
            // A registered model's policy is sized by its data: it must take this env's
            // observations (qpos then qvel) and give its actions.
            if config.spec.id.model().is_some() {
                let env = config.spec.build()?;
                let (obs, act) = (net.config().obs_dim, net.config().act_dim);
                if (obs, act) != (env.obs_dim(), env.action_space().dim()) {
                    return Err(RolloutError::PolicySizes {
                        path: p.clone(),
                        obs,
                        act,
                        env_obs: env.obs_dim(),
                        env_act: env.action_space().dim(),
                    });
                }
            }
            Some(net)
        }
        _ => None,
    };
    rollout_with(config, net.as_ref().map(AnyPolicy::as_policy_ref), sink)
}

/// [`rollout`] with a network already in memory (for a `PolicyChoice::Checkpoint`; its path
/// is then only the name recorded in the trajectories).
pub fn rollout_with(
    config: &RolloutConfig,
    net: Option<PolicyRef<'_>>,
    sink: impl FnMut(&Trajectory) -> Result<(), RolloutError>,
) -> Result<RolloutSummary, RolloutError> {
    rollout_impl(config, net, sink, true)
}

/// [`rollout_with`] with every episode simulated from its reset, branch pairs included (each
/// re-simulating the prefix its group shares): the reference the snapshot path is checked
/// against, bit for bit. Slower; nothing else uses it.
pub fn rollout_resimulated(
    config: &RolloutConfig,
    net: Option<PolicyRef<'_>>,
    sink: impl FnMut(&Trajectory) -> Result<(), RolloutError>,
) -> Result<RolloutSummary, RolloutError> {
    rollout_impl(config, net, sink, false)
}

fn rollout_impl(
    config: &RolloutConfig,
    net: Option<PolicyRef<'_>>,
    mut sink: impl FnMut(&Trajectory) -> Result<(), RolloutError>,
    snapshots: bool,
) -> Result<RolloutSummary, RolloutError> {
    if config.episodes == 0 {
        return Err(RolloutError::NoEpisodes);
    }
    if matches!(config.policy, PolicyChoice::Checkpoint(_)) != net.is_some() {
        panic!("rollout_with: a network goes with a checkpoint policy, and only with one");
    }
    if config.group == 0 {
        return Err(RolloutError::Group);
    }
    if !(config.temperature.is_finite() && config.temperature >= 0.0) {
        return Err(RolloutError::Temperature(config.temperature));
    }
    if config.branch_before_end.is_some() && config.branch.is_none() {
        return Err(RolloutError::BeforeEnd);
    }
    if let Some(w) = config.branch {
        let max = config.spec.build()?.max_episode_steps();
        if w == 0 || w > max || config.deterministic || net.is_none() {
            return Err(RolloutError::Branch {
                window: w,
                max_steps: max,
            });
        }
    }
    config.spec.build()?; // fail early (unknown model, ...) before starting workers
    let threads = config
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| RolloutError::Threads(threads, e.to_string()))?;
    let n = config.episodes;
    let g = config.group;
    // Whole groups per chunk (a branch group is simulated together).
    let chunk = (threads * 8).max(1).div_ceil(g) * g;
    let run_chunk = |start: usize, end: usize| -> Vec<Result<Trajectory, RolloutError>> {
        pool.install(|| {
            if let (Some(w), false, true) = (config.branch, config.deterministic, snapshots) {
                let groups: Vec<Result<Vec<Trajectory>, RolloutError>> = (start / g
                    ..=(end - 1) / g)
                    .into_par_iter()
                    .map_init(
                        || config.spec.build(),
                        |env, grp| {
                            let env = env.as_mut().map_err(|e| RolloutError::Sim(e.clone()))?;
                            run_group_branched(env.as_mut(), config, net, grp, w, end)
                        },
                    )
                    .collect();
                return groups
                    .into_iter()
                    .flat_map(|r| match r {
                        Ok(ts) => ts.into_iter().map(Ok).collect::<Vec<_>>(),
                        Err(e) => vec![Err(e)],
                    })
                    .collect();
            }
            // Windows placed before the end: one deterministic episode per group first.
            let placed: BTreeMap<usize, [usize; 2]> = match (
                config.branch,
                config.branch_before_end,
                config.deterministic,
            ) {
                (Some(w), Some(k), false) => {
                    let r: Result<BTreeMap<_, _>, RolloutError> = (start / g..=(end - 1) / g)
                        .into_par_iter()
                        .map_init(
                            || config.spec.build(),
                            |env, grp| {
                                let env = env.as_mut().map_err(|e| RolloutError::Sim(e.clone()))?;
                                Ok((grp, group_window(env.as_mut(), config, net, grp, w, k)?))
                            },
                        )
                        .collect();
                    match r {
                        Ok(m) => m,
                        Err(e) => return vec![Err(e)],
                    }
                }
                _ => BTreeMap::new(),
            };
            (start..end)
                .into_par_iter()
                .map_init(
                    || config.spec.build(),
                    |env, i| {
                        let env = env.as_mut().map_err(|e| RolloutError::Sim(e.clone()))?;
                        run_episode(env.as_mut(), config, net, i, placed.get(&(i / g)).copied())
                    },
                )
                .collect()
        })
    };
    let run_chunk = &run_chunk;
    let mut summary = RolloutSummary::default();
    let mut returns = Vec::with_capacity(n);
    // Pipelined: the workers simulate the next chunk while this thread hands the last one to
    // the sink (serialising and writing it), so the file's I/O overlaps the physics.
    std::thread::scope(|scope| -> Result<(), RolloutError> {
        let mut next = Some(scope.spawn(move || run_chunk(0, chunk.min(n))));
        let mut start = 0;
        while let Some(handle) = next.take() {
            let batch = handle.join().expect("a rollout worker panicked");
            let end = (start + chunk).min(n);
            if end < n {
                let after = (end + chunk).min(n);
                next = Some(scope.spawn(move || run_chunk(end, after)));
            }
            for t in batch {
                let t = t?;
                summary.add(&t, &mut returns);
                sink(&t)?;
            }
            start = end;
        }
        Ok(())
    })?;
    Ok(summary.finish(&returns))
}

/// `pairlab rollout`: runs episodes and writes them to `out` (Parquet or JSON lines, by its
/// extension), atomically.
/// `progress` is called with the number of episodes written so far.
pub fn rollout_to_file(
    config: &RolloutConfig,
    out: &Path,
    progress: impl Fn(usize),
) -> Result<RolloutSummary, RolloutError> {
    let mut writer = TrajectoryWriter::create(out)?;
    let mut written = 0;
    let summary = rollout(config, |t| {
        writer.write(t)?;
        written += 1;
        progress(written);
        Ok(())
    })?;
    writer.finish()?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_redrawn_branch_start_is_uniform_over_the_episode() {
        // The groups whose first draw fell past a 300-step episode: their redrawn starts must
        // spread over 0..300 (mean ~150), not over its later part as a reused draw would (~200).
        let starts: Vec<usize> = (0..20_000u64)
            .filter(|&s| branch_window(s, 1, 1000)[0] >= 300)
            .map(|s| branch_redraw(s, 1, 300)[0])
            .collect();
        assert!(starts.len() > 10_000, "{}", starts.len());
        assert!(starts.iter().all(|&s| s < 300));
        let mean = starts.iter().sum::<usize>() as f64 / starts.len() as f64;
        assert!((mean - 149.5).abs() < 5.0, "mean redrawn start {mean}");
        let early = starts.iter().filter(|&&s| s < 150).count() as f64 / starts.len() as f64;
        assert!(
            (early - 0.5).abs() < 0.03,
            "share in the first half {early}"
        );
    }

    #[test]
    fn a_window_before_the_end_ends_within_the_last_k_steps_and_spreads_over_them() {
        let (w, k, len) = (20, 60, 400);
        let windows: Vec<[usize; 2]> = (0..5_000u64)
            .map(|s| branch_before_end(s, w, k, len))
            .collect();
        for &[s, e] in &windows {
            assert_eq!(e - s, w);
            assert!(s >= len - k && e <= len, "[{s}, {e}) of {len}");
        }
        let starts: Vec<usize> = windows.iter().map(|w| w[0]).collect();
        assert_eq!(starts.iter().min(), Some(&(len - k)));
        assert_eq!(starts.iter().max(), Some(&(len - w)));
        let mean = starts.iter().sum::<usize>() as f64 / starts.len() as f64;
        assert!((mean - 360.0).abs() < 1.0, "mean start {mean}");
        // Shorter than K: the whole episode; shorter than the window: from its start.
        assert!((0..200u64).all(|s| branch_before_end(s, 20, 60, 45)[1] <= 45));
        assert_eq!(branch_before_end(7, 20, 60, 10), [0, 20]);
        // K below the window counts as the window.
        assert_eq!(branch_before_end(7, 20, 5, 400), [380, 400]);
    }
}
