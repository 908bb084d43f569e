//! What a job is asked to do: `{"kind": ..., "params": {...}}`, parsed once at the edge into
//! typed parameters ([`JobSpec::parse`]). Every parameter has a default, in one place: the
//! algorithm's own config (`DpoConfig`, `BcConfig`, `PpoConfig`, flattened into the job) or the
//! job's `impl Default`. `/api/v1/jobs/defaults` and the admin form show [`defaults`].

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::data::prefs::Score;
use crate::learn::bc::BcConfig;
use crate::learn::dpo::{DpoConfig, DpoLoss, Variant};
use crate::learn::ppo::PpoConfig;
use crate::learn::sac::SacConfig;
use crate::learn::search::SearchSpace;
use crate::learn::select::Strategy;
use crate::project::dataset::Sources;
use crate::rollout::PolicyChoice;
use crate::sim::EnvId;

/// A job and its parameters, as the API takes them.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "kind", content = "params", rename_all = "snake_case")]
pub enum JobSpec {
    GeneratePairs(GeneratePairs),
    TrainDpo(TrainDpo),
    TrainBc(TrainBc),
    TrainPpo(TrainPpo),
    TrainSac(TrainSac),
    Evaluate(Evaluate),
    ImportMinari(ImportMinari),
    RenderPairs(RenderPairs),
    DpoSearch(DpoSearch),
    ActiveLearning(ActiveLearning),
}

/// The final evaluation of a result and of its base on the same fresh seeds (`seed..`, apart
/// from the selection seeds 1,000,000.. and from generate_pairs' start states), for the results
/// table with the paired difference. Fewer than 2 episodes: none.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct FinalEval {
    #[serde(rename = "final_eval_episodes")]
    pub episodes: usize,
    #[serde(rename = "final_eval_seed")]
    pub seed: u64,
}

impl Default for FinalEval {
    fn default() -> Self {
        FinalEval {
            episodes: 500,
            seed: 2_000_000,
        }
    }
}

/// Pairs from one start state each, from a policy at a temperature (the paper: 1.25 Pusher).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct GeneratePairs {
    /// random, zero, or a checkpoint path on the server.
    pub policy: PolicyChoice,
    pub env: EnvId,
    pub pairs: usize,
    pub temperature: f32,
    pub seed: u64,
    /// Render the videos now; otherwise the server renders ahead of the labelers (a
    /// `render_pairs` job whenever fewer than a few pairs are ready).
    pub render: bool,
    /// Human labels wanted per pair; 0: synthetic labels only (never rendered or shown);
    /// absent: the project's (`project add --labels-per-pair`, 1 unless set).
    pub labels_per_pair: Option<u32>,
    /// Share of pairs whose synthetic label is the gold answer labelers are checked against.
    pub gold_fraction: f64,
    /// Share of pairs shown twice to the same labeler (self-agreement).
    pub repeat_fraction: f64,
    /// Branch pairs: the noise only in a window of this many steps, the mean elsewhere
    /// (`rollout --branch`). Absent: the paper's whole-episode sampling.
    pub branch: Option<usize>,
    /// Branch pairs at the base's failures (`rollout --branch-before-end`): where the
    /// deterministic episode from a pair's start ends early, the window is drawn among its
    /// last this-many steps. Needs `branch`.
    pub branch_before_end: Option<usize>,
    /// Add only the pairs in which a trajectory terminated before the time limit (`pairs add
    /// --only-terminated`); `pairs` is how many are rolled out.
    pub only_terminated: bool,
    /// What the synthetic labels compare: `return` (the paper's) or `task` (the return without
    /// the noise's own control cost, `label synthetic --score task`).
    pub score: Score,
    /// Segment labeling: each pair shown as clips of this many steps (`pairs add --segment`);
    /// absent: whole episodes.
    pub segment: Option<usize>,
    /// The segment's first step; absent: drawn per pair (`pairs add --segment-start`).
    pub segment_start: Option<usize>,
    /// The project the pairs join (`pairs add --project`); absent: `default`.
    pub project: Option<String>,
}

impl GeneratePairs {
    /// The segment spec these parameters ask for.
    pub fn segment_spec(&self) -> Option<crate::data::segment::SegmentSpec> {
        self.segment.map(|steps| crate::data::segment::SegmentSpec {
            steps,
            start: self.segment_start,
        })
    }
}

impl Default for GeneratePairs {
    fn default() -> Self {
        GeneratePairs {
            policy: PolicyChoice::Random,
            env: EnvId::PusherV5,
            pairs: 20,
            temperature: 1.25,
            seed: 0,
            render: true,
            labels_per_pair: None,
            gold_fraction: 0.1,
            repeat_fraction: 0.05,
            branch: None,
            branch_before_end: None,
            only_terminated: false,
            score: Score::Return,
            segment: None,
            segment_start: None,
            project: None,
        }
    }
}

/// DPO on the stored preferences; every `DpoConfig` field is a parameter.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainDpo {
    /// The base checkpoint on the server (also the frozen reference).
    pub base: String,
    #[serde(flatten)]
    pub dpo: DpoConfig,
    /// Which labels: human, synthetic or both.
    pub labels: Sources,
    /// Only pairs whose labels agree at least this much.
    pub min_agreement: Option<f64>,
    /// Only this labeler's labels.
    pub labeler: Option<String>,
    /// Only this project's labels; absent: every project's (which must then be of one env).
    pub project: Option<String>,
    #[serde(flatten)]
    pub final_eval: FinalEval,
}

/// Behaviour cloning; every `BcConfig` field is a parameter.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainBc {
    /// A pairlab trajectory file on the server.
    pub data: String,
    #[serde(flatten)]
    pub bc: BcConfig,
}

/// PPO from scratch; every `PpoConfig` field is a parameter.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainPpo {
    pub env: EnvId,
    #[serde(flatten)]
    pub ppo: PpoConfig,
    /// Deterministic evaluation episodes at the end.
    pub eval_episodes: usize,
}

impl Default for TrainPpo {
    fn default() -> Self {
        TrainPpo {
            env: EnvId::PusherV5,
            ppo: PpoConfig::default(),
            eval_episodes: 20,
        }
    }
}

/// SAC from scratch into a named run, `<data>/runs/<run>/`: the deterministic actor as a
/// checkpoint, `metrics.json`, and the resume state in `resume/`. A run that exists is resumed
/// where its last checkpoint left it (bit for bit as if never stopped), so a cancelled, failed
/// or killed job loses at most `checkpoint_every` steps and the next job with the same `run`
/// goes on; the settings that shape the run must then be the same. Every `SacConfig` field is a
/// parameter (`total_steps`: how far the run goes).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainSac {
    pub env: EnvId,
    /// The run's name: letters, digits, `-` and `_`.
    pub run: String,
    #[serde(flatten)]
    pub sac: SacConfig,
    /// Deterministic evaluation episodes at the end (seeds 1,000,000..), a results-table row.
    pub eval_episodes: usize,
}

impl Default for TrainSac {
    fn default() -> Self {
        TrainSac {
            env: EnvId::HumanoidV5,
            run: String::new(),
            sac: SacConfig::default(),
            eval_episodes: 10,
        }
    }
}

/// A checkpoint's deterministic return over `episodes` seeds `seed..`, a results-table row.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct Evaluate {
    pub checkpoint: String,
    pub episodes: usize,
    pub seed: u64,
    /// The policy it was fine-tuned from (its change is shown against it).
    pub base: Option<String>,
    /// The row's name (default: the checkpoint's path).
    pub name: Option<String>,
}

impl Default for Evaluate {
    fn default() -> Self {
        Evaluate {
            checkpoint: String::new(),
            episodes: 100,
            seed: 0,
            base: None,
            name: None,
        }
    }
}

/// The paper's coarse-to-fine search ([`crate::learn::search`]): each trial a DPO run scored by
/// its kept epoch's return on the selection seeds; the best trial's policy is kept and
/// evaluated against the base.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct DpoSearch {
    pub base: String,
    pub variant: Variant,
    pub labels: Sources,
    pub min_agreement: Option<f64>,
    /// Only this project's labels.
    pub project: Option<String>,
    #[serde(flatten)]
    pub space: SearchSpace,
    /// Epochs per trial (the paper's 10); every epoch, 0 included, is a candidate, so the
    /// search also chooses how long to train.
    pub epochs: usize,
    pub loss: DpoLoss,
    pub length_norm: bool,
    /// Pairs per optimizer step, as `train_dpo`'s.
    pub batch: usize,
    /// As `train_dpo`'s: the gradient's global norm clipped to this (none by default).
    pub max_grad_norm: Option<f64>,
    /// Per-epoch evaluation episodes on the selection seeds.
    pub eval_episodes: usize,
    #[serde(flatten)]
    pub final_eval: FinalEval,
    pub seed: u64,
}

impl Default for DpoSearch {
    fn default() -> Self {
        let d = DpoConfig::default();
        DpoSearch {
            base: String::new(),
            variant: d.variant,
            labels: Sources::Human,
            min_agreement: None,
            project: None,
            space: SearchSpace::default(),
            epochs: d.epochs,
            loss: d.loss,
            length_norm: d.length_norm,
            batch: d.batch,
            max_grad_norm: d.max_grad_norm,
            eval_episodes: d.eval_episodes,
            final_eval: FinalEval::default(),
            seed: 0,
        }
    }
}

impl DpoSearch {
    /// Each trial's DPO settings before the search sets lr, beta and lambda.
    pub fn dpo(&self) -> DpoConfig {
        DpoConfig {
            variant: self.variant,
            loss: self.loss,
            length_norm: self.length_norm,
            epochs: self.epochs,
            batch: self.batch,
            max_grad_norm: self.max_grad_norm,
            eval_episodes: self.eval_episodes,
            seed: self.seed,
            ..DpoConfig::default()
        }
    }
}

/// How an active-learning job grows its dataset.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActiveMode {
    /// The paper's Algorithm 1: one ordering per strategy, fixed by the base policy; DPO on
    /// each prefix of `sizes`.
    #[default]
    Sweep,
    /// Rounds: `batch` more pairs chosen by the current policy (the last round's result),
    /// then DPO retrained from the base on every pair chosen so far, evaluated, and made the
    /// current policy. With `on_policy`, each round's candidates are fresh pairs rolled out
    /// from the current policy and labelled synthetically.
    Iterative,
}

/// The paper's active learning. `sweep` (its Algorithm 1): the dataset starts with
/// `seed_pairs` (5) random pairs, the same for every strategy, and grows to each size with the
/// pairs each strategy picks next ([`Strategy`]), DPO trained on each. `iterative`: the same
/// start, then `rounds` rounds that re-select by the current policy (see [`ActiveMode`]).
/// Every result is evaluated paired with the base on the same held-out seeds
/// (`final_eval_seed..`), as a curve of the paired difference (with its 95% CI) against the
/// label budget.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct ActiveLearning {
    pub base: String,
    pub mode: ActiveMode,
    /// `sweep`: the dataset sizes.
    pub sizes: Vec<usize>,
    /// Random pairs every strategy starts from (the paper's 5).
    pub seed_pairs: usize,
    pub strategies: Vec<Strategy>,
    /// `iterative`: rounds after the seed pairs.
    pub rounds: usize,
    /// `iterative`: pairs added per round.
    pub batch: usize,
    /// `iterative`: candidates are fresh pairs from the current policy each round (synthetic
    /// labels by `score`) instead of the stored labelled pairs.
    pub on_policy: bool,
    /// `on_policy`: candidate pairs rolled out per round.
    pub pool: usize,
    /// `on_policy`: the pairs' noise scale (default: the paper's for the env, 1.25 Pusher,
    /// 0.33 Humanoid).
    pub temperature: Option<f32>,
    /// `on_policy`: a branch window (`rollout --group 2`'s default, 1 step); `null` samples
    /// whole episodes.
    pub branch: Option<usize>,
    /// `on_policy`: what the synthetic labels compare.
    pub score: Score,
    /// Synthetic by default: a sweep needs the largest size's labels.
    pub labels: Sources,
    pub variant: Variant,
    pub beta: f64,
    pub lr: f64,
    pub epochs: usize,
    /// Pairs per DPO optimizer step (`train_dpo`'s `batch`; `batch` here is the pairs added
    /// per round).
    pub dpo_batch: usize,
    /// `train_dpo`'s `max_grad_norm`: the gradient's global norm clipped to this (none by
    /// default).
    pub max_grad_norm: Option<f64>,
    /// Per-epoch evaluation episodes (picks each run's kept epoch, on the selection seeds);
    /// fewer than a single DPO job's, as a job makes many runs.
    pub eval_episodes: usize,
    /// The evaluation of each run's result and of the base, on the same seeds.
    pub final_eval_episodes: usize,
    pub final_eval_seed: u64,
    pub seed: u64,
}

impl Default for ActiveLearning {
    fn default() -> Self {
        let d = DpoConfig::default();
        ActiveLearning {
            base: String::new(),
            mode: ActiveMode::Sweep,
            sizes: vec![5, 10, 25, 50, 100],
            seed_pairs: 5,
            strategies: vec![Strategy::Random, Strategy::Gap, Strategy::Uncertainty],
            rounds: 4,
            batch: 25,
            on_policy: false,
            pool: 200,
            temperature: None,
            branch: Some(crate::rollout::DEFAULT_BRANCH_WINDOW),
            score: Score::Return,
            labels: Sources::Synthetic,
            variant: d.variant,
            beta: d.beta,
            lr: d.lr,
            epochs: d.epochs,
            dpo_batch: d.batch,
            max_grad_norm: d.max_grad_norm,
            eval_episodes: 100,
            final_eval_episodes: 200,
            final_eval_seed: FinalEval::default().seed,
            seed: 0,
        }
    }
}

impl ActiveLearning {
    /// One run's DPO settings.
    pub fn dpo(&self) -> DpoConfig {
        DpoConfig {
            variant: self.variant,
            beta: self.beta,
            lr: self.lr,
            epochs: self.epochs,
            batch: self.dpo_batch,
            max_grad_norm: self.max_grad_norm,
            eval_episodes: self.eval_episodes,
            seed: self.seed,
            ..DpoConfig::default()
        }
    }
}

/// Renders the oldest pairs that want human labels and have no videos yet.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct RenderPairs {
    pub pairs: usize,
}

impl Default for RenderPairs {
    fn default() -> Self {
        RenderPairs { pairs: 20 }
    }
}

/// A Minari dataset directory on the server into a trajectory file.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct ImportMinari {
    pub dataset: String,
}

/// The defaults of every job kind (what the admin page's forms start from).
pub fn defaults() -> Value {
    let kinds = [
        JobSpec::GeneratePairs(Default::default()),
        JobSpec::TrainDpo(Default::default()),
        JobSpec::TrainBc(Default::default()),
        JobSpec::TrainPpo(Default::default()),
        JobSpec::TrainSac(Default::default()),
        JobSpec::Evaluate(Default::default()),
        JobSpec::ImportMinari(Default::default()),
        JobSpec::ActiveLearning(Default::default()),
        JobSpec::DpoSearch(Default::default()),
        JobSpec::RenderPairs(Default::default()),
    ];
    let mut out = serde_json::Map::new();
    for k in kinds {
        let v = serde_json::to_value(&k).unwrap_or_default();
        out.insert(k.kind().to_string(), v["params"].clone());
    }
    Value::Object(out)
}

impl JobSpec {
    pub fn kind(&self) -> &'static str {
        match self {
            JobSpec::GeneratePairs(_) => "generate_pairs",
            JobSpec::TrainDpo(_) => "train_dpo",
            JobSpec::TrainBc(_) => "train_bc",
            JobSpec::TrainPpo(_) => "train_ppo",
            JobSpec::TrainSac(_) => "train_sac",
            JobSpec::Evaluate(_) => "evaluate",
            JobSpec::ImportMinari(_) => "import_minari",
            JobSpec::RenderPairs(_) => "render_pairs",
            JobSpec::DpoSearch(_) => "dpo_search",
            JobSpec::ActiveLearning(_) => "active_learning",
        }
    }

    /// A request body `{"kind": ..., "params": {...}}` into a spec. Unknown kinds, unknown
    /// parameters (a typo must not silently fall back to a default) and values of the wrong
    /// type are refused, naming them.
    pub fn parse(body: Value) -> Result<JobSpec, String> {
        let given: Vec<String> = match body.get("params") {
            None | Some(Value::Null) => Vec::new(),
            Some(Value::Object(m)) => m.keys().cloned().collect(),
            Some(_) => return Err("params must be an object".into()),
        };
        let mut body = body;
        if body.get("params").is_none_or(Value::is_null)
            && let Some(o) = body.as_object_mut()
        {
            o.insert("params".into(), json!({}));
        }
        let spec: JobSpec = serde_json::from_value(body).map_err(|e| e.to_string())?;
        // Serde's `flatten` cannot deny unknown fields, so compare with what the spec has.
        let known = serde_json::to_value(&spec).map_err(|e| e.to_string())?;
        let known = known["params"].as_object().cloned().unwrap_or_default();
        let unknown: Vec<&String> = given.iter().filter(|k| !known.contains_key(*k)).collect();
        if !unknown.is_empty() {
            let mut names: Vec<&String> = known.keys().collect();
            names.sort();
            return Err(format!(
                "unknown parameter{} {} for {}; it takes {}",
                if unknown.len() == 1 { "" } else { "s" },
                unknown
                    .iter()
                    .map(|k| format!("`{k}`"))
                    .collect::<Vec<_>>()
                    .join(", "),
                spec.kind(),
                names
                    .iter()
                    .map(|k| k.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        // Training from scratch needs an env's reward: a registered model has none.
        let from_scratch = match &spec {
            JobSpec::TrainPpo(p) => Some((p.env, "PPO")),
            JobSpec::TrainSac(s) => Some((s.env, "SAC")),
            _ => None,
        };
        if let Some((env, what)) = from_scratch {
            env.native(what).map_err(|e| e.to_string())?;
        }
        Ok(spec)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_job_takes_its_defaults_from_the_algorithms_config() {
        let JobSpec::TrainDpo(t) =
            JobSpec::parse(json!({"kind": "train_dpo", "params": {"base": "b", "beta": 0.5}}))
                .unwrap()
        else {
            panic!("not train_dpo")
        };
        assert_eq!(t.dpo.beta, 0.5);
        let d = DpoConfig::default();
        assert_eq!(
            (t.dpo.lr, t.dpo.epochs, t.dpo.batch),
            (d.lr, d.epochs, d.batch)
        );
        assert_eq!(defaults()["train_dpo"]["lambda"], json!(d.lambda));
        assert_eq!(
            defaults()["train_ppo"]["steps"],
            json!(PpoConfig::default().steps)
        );
        assert_eq!(
            defaults()["train_bc"]["window"],
            json!(BcConfig::default().window)
        );
        // An active-learning job's runs train with its DPO settings, the rest train_dpo's.
        let JobSpec::ActiveLearning(a) = JobSpec::parse(json!({"kind": "active_learning",
            "params": {"base": "b", "dpo_batch": 8, "max_grad_norm": 1.0, "lr": 5e-5}}))
        .unwrap() else {
            panic!("not active_learning")
        };
        let c = a.dpo();
        assert_eq!(
            (c.batch, c.max_grad_norm, c.lr, c.beta),
            (8, Some(1.0), 5e-5, d.beta)
        );
        assert_eq!(defaults()["active_learning"]["dpo_batch"], json!(d.batch));
        let JobSpec::DpoSearch(s) = JobSpec::parse(json!({"kind": "dpo_search",
            "params": {"base": "b", "batch": 8, "max_grad_norm": 1.0}}))
        .unwrap() else {
            panic!("not dpo_search")
        };
        let c = s.dpo();
        assert_eq!((c.batch, c.max_grad_norm, c.lr), (8, Some(1.0), d.lr));
    }

    #[test]
    fn unknown_parameters_and_bad_values_are_refused_by_name() {
        let e = JobSpec::parse(json!({"kind": "train_dpo", "params": {"base": "b", "betta": 1}}))
            .unwrap_err();
        assert!(e.contains("unknown parameter `betta` for train_dpo"), "{e}");
        assert!(e.contains("beta"), "{e}");
        let e =
            JobSpec::parse(json!({"kind": "train_dpo", "params": {"variant": "sft"}})).unwrap_err();
        assert!(e.contains("sft"), "{e}");
        let e =
            JobSpec::parse(json!({"kind": "train_ppo", "params": {"env": "Ant-v5"}})).unwrap_err();
        assert!(e.contains("Ant-v5"), "{e}");
        assert!(JobSpec::parse(json!({"kind": "fly"})).is_err());
        assert!(JobSpec::parse(json!({"kind": "render_pairs", "params": [1]})).is_err());
        // No params at all: every default.
        assert!(matches!(
            JobSpec::parse(json!({"kind": "render_pairs"})),
            Ok(JobSpec::RenderPairs(RenderPairs { pairs: 20 }))
        ));
    }

    #[test]
    fn a_missing_required_path_is_named() {
        let s = JobSpec::parse(json!({"kind": "train_dpo", "params": {}})).unwrap();
        let e = s
            .check(&crate::jobs::limits::Machine::unlimited())
            .unwrap_err();
        assert_eq!(e, "base checkpoint is required");
    }

    #[test]
    fn every_kind_round_trips_through_its_stored_form() {
        for (kind, params) in defaults().as_object().unwrap() {
            let v = json!({"kind": kind, "params": params});
            let s = JobSpec::parse(v.clone()).unwrap();
            assert_eq!(serde_json::to_value(&s).unwrap(), v, "{kind}");
        }
    }

    #[test]
    fn the_openapi_document_names_every_kind() {
        fn kinds(v: &Value) -> Option<Vec<String>> {
            if let Some(e) = v.pointer("/properties/kind/enum") {
                return serde_json::from_value(e.clone()).ok();
            }
            match v {
                Value::Object(m) => m.values().find_map(kinds),
                Value::Array(a) => a.iter().find_map(kinds),
                _ => None,
            }
        }
        let doc = serde_json::to_value(crate::web::openapi::document()).unwrap();
        let mut listed = kinds(&doc).expect("a kind enum");
        let mut known: Vec<String> = defaults().as_object().unwrap().keys().cloned().collect();
        listed.sort();
        known.sort();
        assert_eq!(listed, known);
    }
}
