//! # mesoflow runtime
//!
//! The loader, case files, particles, the coupled time step, I/O and the
//! command-line interface of mesoflow. Models live in plugins (see
//! `mesoflow-abi`); this crate never links them.
//!
//! The whole coupled algorithm is [`sim::Simulation::step`].

pub mod bench;
pub mod case;
pub mod check;
pub mod checkpoint;
pub mod collide;
pub mod compare;
pub mod deposit;
pub mod host;
pub mod interp;
pub mod loader;
pub mod output;
pub mod particles;
pub mod progress;
pub mod report;
pub mod run;
pub(crate) mod rundir;
pub mod sim;
pub mod spans;
pub mod study;

pub use case::Case;
pub use loader::Registry;
pub use sim::Simulation;
