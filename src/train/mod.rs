//! Imitation learning: recording expert demonstrations and behaviour cloning of the GNN policy.

pub mod bc;
pub mod dataset;

pub use bc::{EpochReport, TrainOptions, train};
pub use dataset::{
    Demonstration, Sample, demonstration_to_json_line, parse_demonstrations, record_episode, samples_of,
};
