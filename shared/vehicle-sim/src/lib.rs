//! `terrain-ipp vehicle-sim`: a vehicle that speaks MAVLink like an autopilot.

pub mod events;
pub mod faults;
pub mod garbage;
pub mod model;
pub mod modes;
pub mod truth;
