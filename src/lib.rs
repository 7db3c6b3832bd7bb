//! The front end's library: the in-process mission (`sim`), the benchmark (`bench`) and the
//! survey of a user's own poses (`survey`). They sit with the front end because they drive the
//! libraries end to end (policy, simulated world, record) and nothing else calls them.

pub mod bench;
pub mod sim;
pub mod survey;

#[cfg(test)]
mod report_tests;
