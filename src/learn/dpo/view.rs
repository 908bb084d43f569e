//! A job's view of [`DpoConfig`]: the job holds the whole config (what `train_dpo` runs with)
//! while its parameters show only the fields it lets a user set, some under its own names. A
//! search sets `lr`, `beta` and `lambda` itself, so it does not take them; an active-learning
//! job's `batch` is the pairs added per round, so DPO's is its `dpo_batch`.
//!
//! Used as `#[serde(flatten, with = "dpo_params")]`, the module declared by
//! `dpo_view_serde!(dpo_params, VIEW)`, so the job's JSON is its own fields and the view's side
//! by side.

use serde::de::Error as _;
use serde::ser::Error as _;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::{Map, Value};

use super::DpoConfig;

/// Which `DpoConfig` fields a job takes, as `(parameter, field)`, and the config it starts
/// from where a parameter is not given.
pub struct DpoView {
    pub fields: &'static [(&'static str, &'static str)],
    pub defaults: fn() -> DpoConfig,
}

impl DpoView {
    /// The view's parameters of `c`.
    pub fn params(&self, c: &DpoConfig) -> Result<Map<String, Value>, serde_json::Error> {
        let all = serde_json::to_value(c)?;
        let mut out = Map::new();
        for (param, field) in self.fields {
            out.insert((*param).into(), all[*field].clone());
        }
        Ok(out)
    }

    /// `defaults` with the view's parameters in `given` set; every other key of `given` is
    /// the job's own (or unknown, which the job's parse names).
    pub fn config(&self, given: &Map<String, Value>) -> Result<DpoConfig, serde_json::Error> {
        let mut all = serde_json::to_value((self.defaults)())?;
        for (param, field) in self.fields {
            if let Some(v) = given.get(*param) {
                all[*field] = v.clone();
            }
        }
        serde_json::from_value(all)
    }

    pub fn serialize<S: Serializer>(&self, c: &DpoConfig, s: S) -> Result<S::Ok, S::Error> {
        self.params(c).map_err(S::Error::custom)?.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(&self, d: D) -> Result<DpoConfig, D::Error> {
        let given = Map::<String, Value>::deserialize(d)?;
        self.config(&given).map_err(D::Error::custom)
    }
}

/// Declares `mod $name` with the `serialize` and `deserialize` that
/// `#[serde(flatten, with = "$name")]` calls, through the [`DpoView`] constant `$view` of the
/// enclosing module.
macro_rules! serde_module {
    ($name:ident, $view:ident) => {
        mod $name {
            use $crate::learn::dpo::DpoConfig;

            pub fn serialize<S: serde::Serializer>(c: &DpoConfig, s: S) -> Result<S::Ok, S::Error> {
                super::$view.serialize(c, s)
            }

            pub fn deserialize<'de, D: serde::Deserializer<'de>>(
                d: D,
            ) -> Result<DpoConfig, D::Error> {
                super::$view.deserialize(d)
            }
        }
    };
}
pub(crate) use serde_module;

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    const VIEW: DpoView = DpoView {
        fields: &[("beta", "beta"), ("dpo_batch", "batch")],
        defaults: || DpoConfig {
            eval_episodes: 7,
            ..DpoConfig::default()
        },
    };

    #[test]
    fn a_view_shows_and_sets_only_its_fields_under_its_names() {
        let given = json!({"dpo_batch": 8, "batch": 3, "lr": 1.0});
        let c = VIEW.config(given.as_object().unwrap()).unwrap();
        let d = DpoConfig::default();
        assert_eq!(
            (c.batch, c.lr, c.beta, c.eval_episodes),
            (8, d.lr, d.beta, 7)
        );
        assert_eq!(
            Value::Object(VIEW.params(&c).unwrap()),
            json!({"beta": d.beta, "dpo_batch": 8})
        );
        let e = VIEW
            .config(json!({"beta": "high"}).as_object().unwrap())
            .unwrap_err();
        assert!(e.to_string().contains("high"), "{e}");
    }
}
