//! A labeling project's contents, above the store: trajectories brought in as pairs
//! ([`ingest`]), the labelled pairs selected for training or export ([`dataset`]), and the
//! labels' quality (agreement, gold pairs, labeler accuracy: [`quality`]), the labeling queue's
//! order by what a policy would learn most from ([`queue`]), and the data dir's
//! migration from JSON trajectory objects to Parquet ([`migrate`]).

pub mod dataset;
pub mod ingest;
pub mod migrate;
pub mod quality;
pub mod queue;
pub mod table;
