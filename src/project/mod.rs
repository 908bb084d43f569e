//! A labeling project's contents, above the store: trajectories brought in as pairs
//! ([`ingest`]), the labelled pairs selected for training or export ([`dataset`]), and the
//! labels' quality (agreement, gold pairs, labeler accuracy: [`quality`]), and the data dir's
//! migration from JSON trajectory objects to Parquet ([`migrate`]).

pub mod dataset;
pub mod ingest;
pub mod migrate;
pub mod quality;
pub mod table;
