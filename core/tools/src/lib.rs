//! # mesoflow tools
//!
//! What researchers run around the engine (`mesoflow`): `check` (a case's
//! groups, limits, estimates and advice), `study` (speed against error),
//! `compare` (A/B statistics), `report` (figures) and `bench` (the drag
//! interface benchmark), and the `mesoflow` command line on top. The engine
//! depends on none of this: no plotting or statistics-test crate is linked
//! into a run.
//!
//! The names of the `cit` statistics plugin's tables and columns that
//! these tools read are in [`cit_names`].

pub mod bench;
pub(crate) mod charts;
pub mod check;
pub mod cit_names;
pub mod compare;
pub mod exchange;
pub mod report;
pub mod roofline;
pub(crate) mod rundir;
pub mod stats;
pub mod study;
