//! Query strings parsed into types at the edge: [`Params`] (axum's `Query` whose refusals name
//! the bad parameter), [`Limit`] (a listing's page size, checked as it is read) and [`parsed`]
//! (a value read with its type's `FromStr`, e.g. `source=both`, `format=trl`), [`MinAgreement`]. A handler gets
//! values that are already valid, or the request is refused with 400 `bad_query` before it
//! runs.

use std::fmt::Display;
use std::str::FromStr;

use axum::extract::rejection::QueryRejection;
use axum::extract::{FromRequestParts, Query};
use serde::{Deserialize, Deserializer};

use super::error::ApiError;

/// `Query<T>` whose rejections name the bad parameter.
#[derive(FromRequestParts)]
#[from_request(via(Query), rejection(ApiError))]
pub struct Params<T>(pub T);

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        ApiError::new(r.status(), "bad_query", r.body_text())
    }
}

/// How many items a listing returns at most: 1 to [`Limit::MAX`], [`Limit::DEFAULT`] unless
/// given.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limit(i64);

impl Limit {
    pub const DEFAULT: i64 = 100;
    pub const MAX: i64 = 1000;

    pub fn get(self) -> i64 {
        self.0
    }
}

impl Default for Limit {
    fn default() -> Limit {
        Limit(Limit::DEFAULT)
    }
}

impl<'de> Deserialize<'de> for Limit {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Limit, D::Error> {
        let n = i64::deserialize(d)?;
        if !(1..=Limit::MAX).contains(&n) {
            return Err(serde::de::Error::custom(format!(
                "limit must be 1 to {}, got {n}",
                Limit::MAX
            )));
        }
        Ok(Limit(n))
    }
}

/// A value read with its type's `FromStr`, whose error (e.g. `unknown export format "csv";
/// use ...`) becomes the refusal's message.
pub fn parsed<'de, D, T>(d: D) -> Result<T, D::Error>
where
    D: Deserializer<'de>,
    T: FromStr,
    T::Err: Display,
{
    let s = String::deserialize(d)?;
    s.parse().map_err(serde::de::Error::custom)
}

/// `min_agreement`: the share of a pair's labels that must agree, 0 to 1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MinAgreement(pub f64);

impl<'de> Deserialize<'de> for MinAgreement {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<MinAgreement, D::Error> {
        let a = f64::deserialize(d)?;
        if !(0.0..=1.0).contains(&a) {
            return Err(serde::de::Error::custom(format!(
                "min_agreement must be between 0 and 1, got {a}"
            )));
        }
        Ok(MinAgreement(a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::export::ExportFormat;

    #[derive(Deserialize, Debug)]
    #[serde(deny_unknown_fields)]
    struct Q {
        #[serde(default)]
        limit: Limit,
        #[serde(default = "pairlab", deserialize_with = "parsed")]
        format: ExportFormat,
        min_agreement: Option<MinAgreement>,
    }

    fn pairlab() -> ExportFormat {
        ExportFormat::Pairlab
    }

    fn read(q: &str) -> Result<Q, String> {
        let uri: axum::http::Uri = format!("/x?{q}").parse().unwrap();
        Query::<Q>::try_from_uri(&uri)
            .map(|q| q.0)
            .map_err(|e| e.body_text())
    }

    #[test]
    fn query_values_are_typed_as_they_are_read_and_bad_ones_named() {
        let q = read("").unwrap();
        assert_eq!(q.limit.get(), 100);
        assert_eq!(q.format, ExportFormat::Pairlab);
        assert_eq!(q.min_agreement, None);
        let q = read("limit=7&format=trl&min_agreement=0.5").unwrap();
        assert_eq!(q.limit.get(), 7);
        assert_eq!(q.format, ExportFormat::ChosenRejected);
        assert_eq!(q.min_agreement, Some(MinAgreement(0.5)));
        for (bad, says) in [
            ("limit=0", "limit must be 1 to 1000, got 0"),
            ("limit=1001", "limit must be 1 to 1000, got 1001"),
            ("limit=abc", "invalid digit"),
            ("format=csv", "unknown export format \"csv\""),
            (
                "min_agreement=1.5",
                "min_agreement must be between 0 and 1, got 1.5",
            ),
        ] {
            let e = read(bad).unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }
}
