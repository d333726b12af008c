//! Learning the GNN policy: recording expert demonstrations, behaviour cloning with DAgger, and
//! fine-tuning with the simulator's reward.

pub mod bc;
pub mod dataset;
pub mod reinforce;

pub use bc::{DaggerTeacher, EpochReport, TrainObserver, TrainOptions, train};
pub use dataset::{
    Demonstration, ExpertView, Sample, demonstration_to_json_line, parse_demonstrations, record_episode,
    samples_of,
};
pub use reinforce::{FinetuneObserver, FinetuneOptions, IterationReport, Method, finetune};
