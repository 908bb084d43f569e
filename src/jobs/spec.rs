//! What a job is asked to do: `{"kind": ..., "params": {...}}`, parsed once at the edge into
//! typed parameters ([`JobSpec::parse`]), and its stored form: the job row's `kind` and
//! `params_json` columns (migrations/0002_jobs.sql) are the spec's tag and content, written
//! by [`JobSpec::queue`] and read back by [`JobSpec::from_row`], here only. Every parameter has
//! a default, in one place: the algorithm's own config (`DpoConfig`, `BcConfig`, `PpoConfig`,
//! flattened into the job, or a [`crate::learn::dpo::DpoView`] of it) or the job's `impl
//! Default`. `/api/v1/jobs/defaults` and the admin form show [`defaults`].

use crate::store::Pool;
use serde_json::{Value, json};

use super::{JobError, JobSpec};
use crate::store::StoreError;
use crate::store::jobs::{self as db, JobRow};

fn not_a_job(e: impl std::fmt::Display) -> JobError {
    JobError::NotAJob(e.to_string())
}

/// The defaults of every job kind (what the admin page's forms start from).
pub fn defaults() -> Value {
    let mut out = serde_json::Map::new();
    for k in JobSpec::every_default() {
        out.insert(k.kind().to_string(), k.params().unwrap_or_default());
    }
    Value::Object(out)
}

impl JobSpec {
    /// A request body `{"kind": ..., "params": {...}}` into a spec. Unknown kinds, unknown
    /// parameters (a typo must not silently fall back to a default) and values of the wrong
    /// type are refused, naming them.
    pub fn parse(body: Value) -> Result<JobSpec, JobError> {
        let given: Vec<String> = match body.get("params") {
            None | Some(Value::Null) => Vec::new(),
            Some(Value::Object(m)) => m.keys().cloned().collect(),
            Some(_) => return Err(not_a_job("params must be an object")),
        };
        let mut body = body;
        if body.get("params").is_none_or(Value::is_null)
            && let Some(o) = body.as_object_mut()
        {
            o.insert("params".into(), json!({}));
        }
        let spec: JobSpec = serde_json::from_value(body).map_err(not_a_job)?;
        // Serde's `flatten` cannot deny unknown fields, so compare with what the spec has.
        let known = spec.params().map_err(not_a_job)?;
        let known = known.as_object().cloned().unwrap_or_default();
        let unknown: Vec<&String> = given.iter().filter(|k| !known.contains_key(*k)).collect();
        if !unknown.is_empty() {
            let mut names: Vec<&String> = known.keys().collect();
            names.sort();
            return Err(not_a_job(format!(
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
            )));
        }
        spec.admit()?;
        Ok(spec)
    }

    /// Queues the spec as a job row, every default filled in; returns its id.
    pub async fn queue(&self, pool: &Pool) -> Result<i64, StoreError> {
        let params = self
            .params()
            .map_err(|e| StoreError::Invalid(format!("job parameters: {e}")))?;
        db::create(pool, self.kind(), &params).await
    }

    /// The spec a job row holds. A row that no longer parses (written by another version)
    /// is `NotAJob`.
    pub fn from_row(job: &JobRow) -> Result<JobSpec, JobError> {
        serde_json::from_value(json!({"kind": job.kind, "params": job.params})).map_err(not_a_job)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::jobs::kinds::RenderPairs;
    use crate::learn::bc::BcConfig;
    use crate::learn::dpo::DpoConfig;
    use crate::learn::ppo::PpoConfig;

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
        let c = &a.dpo;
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
        let c = &s.dpo;
        assert_eq!((c.batch, c.max_grad_norm, c.lr), (8, Some(1.0), d.lr));
        // The view's parameters and the flattened groups beside it each get theirs.
        let JobSpec::DpoSearch(s) = JobSpec::parse(json!({"kind": "dpo_search",
            "params": {"base": "b", "seed": 3, "trials": 5, "final_eval_episodes": 7}}))
        .unwrap() else {
            panic!("not dpo_search")
        };
        assert_eq!(
            (s.dpo.seed, s.space.trials, s.final_eval.episodes),
            (3, 5, 7)
        );
        let e = JobSpec::parse(json!({"kind": "dpo_search", "params": {"lr": 1e-5}}))
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown parameter `lr` for dpo_search"), "{e}");
    }

    #[test]
    fn unknown_parameters_and_bad_values_are_refused_by_name() {
        let e = JobSpec::parse(json!({"kind": "train_dpo", "params": {"base": "b", "betta": 1}}))
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown parameter `betta` for train_dpo"), "{e}");
        assert!(e.contains("beta"), "{e}");
        let e = JobSpec::parse(json!({"kind": "train_dpo", "params": {"variant": "sft"}}))
            .unwrap_err()
            .to_string();
        assert!(e.contains("sft"), "{e}");
        let e = JobSpec::parse(json!({"kind": "train_ppo", "params": {"env": "Ant-v5"}}))
            .unwrap_err()
            .to_string();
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
        assert_eq!(e.to_string(), "base checkpoint is required");
    }

    /// Every kind's parameters and defaults as `GET /api/v1/jobs/defaults` gave them before
    /// the kinds moved to one file each (stored jobs and API clients hold these names).
    #[test]
    fn the_defaults_are_what_the_api_has_always_given() {
        let before: Value =
            serde_json::from_str(include_str!("../../tests/fixtures/job-defaults.json")).unwrap();
        assert_eq!(defaults(), before);
    }

    /// A kind's name is serde's spelling of its variant: the JSON the API takes.
    #[test]
    fn each_kind_is_named_as_serde_spells_it() {
        for s in JobSpec::every_default() {
            let v = serde_json::to_value(&s).unwrap();
            assert_eq!(v["kind"], json!(s.kind()));
        }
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
