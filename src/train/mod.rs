//! Imitation learning: recording expert demonstrations and behaviour cloning of the GNN policy.

pub mod bc;
pub mod dataset;

pub use bc::{EpochReport, TrainObserver, TrainOptions, train};
pub use dataset::{
    Demonstration, ExpertView, Sample, demonstration_to_json_line, parse_demonstrations, record_episode,
    samples_of,
};
