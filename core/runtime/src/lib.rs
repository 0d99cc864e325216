//! # mesoflow engine
//!
//! The loader, case files, particles, the coupled time step, outputs,
//! checkpoints and runs of mesoflow. Models live in plugins (see
//! `mesoflow-abi`); this crate never links them. The analysis tools
//! (`check`, `study`, `compare`, `report`, `bench`) and the command line
//! are the `mesoflow-tools` crate above it.
//!
//! The whole coupled algorithm is [`sim::Simulation::step`].

pub mod case;
pub mod checkpoint;
pub mod collide;
pub mod deposit;
pub mod exact;
pub mod host;
pub mod interp;
pub mod loader;
pub mod output;
pub mod parallel;
pub mod particles;
pub mod progress;
pub mod run;
pub mod sim;
pub mod spans;

pub use case::Case;
pub use loader::Registry;
pub use sim::Simulation;
