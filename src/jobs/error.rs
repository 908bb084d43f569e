//! Why a job is not queued or not started: the message the API answers with (a 422 naming the
//! problem) and a job's row keeps. How a started job ends short of succeeding is
//! [`super::JobEnd`].

/// A job refused by its parse or its checks; the message names the problem.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum JobError {
    /// Not a job: the body's shape, an unknown kind or parameter, a value of the wrong type.
    #[error("{0}")]
    NotAJob(String),
    /// A job that cannot run as asked: a parameter out of its range, an estimate over what the
    /// machine has free, a setting that could only fail later, an input that is missing or
    /// not a regular file.
    #[error("{0}")]
    Refused(String),
}

impl JobError {
    pub fn refused(message: impl Into<String>) -> JobError {
        JobError::Refused(message.into())
    }
}

impl From<crate::learn::dpo::BadSetting> for JobError {
    fn from(e: crate::learn::dpo::BadSetting) -> Self {
        JobError::Refused(e.0)
    }
}

impl From<crate::sim::SimError> for JobError {
    fn from(e: crate::sim::SimError) -> Self {
        JobError::Refused(e.to_string())
    }
}
