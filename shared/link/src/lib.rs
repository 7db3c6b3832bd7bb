//! The MAVLink link: URLs, transports (UDP, TCP, serial), a framer that counts what it drops,
//! the map <-> autopilot frame conversions, flight-mode numbers and message builders.
//!
//! The `mavlink` crate supplies the messages, serialisation and checksums; this crate owns the
//! sockets and the framing, because bad frames must be counted, not silently skipped.

pub mod framer;
pub mod frames;
pub mod link;
pub mod messages;
pub mod modes;
pub mod url;

/// One `mavlink` version for every user of the link.
pub use mavlink;

/// The dialect both sides speak (ardupilotmega includes common): its messages, enums and
/// flags, e.g. `dialect::MavAutopilot`, `dialect::HEARTBEAT_DATA`.
pub use mavlink::dialects::ardupilotmega as dialect;

/// A message of [`dialect`].
pub type Message = dialect::MavMessage;

pub use framer::{Framer, LinkCounters, Received};
pub use frames::{Geodetic, MapFrame, enu_to_geodetic, geodetic_to_enu};
pub use link::Link;
pub use messages::{command_long, onboard_heartbeat, position_target};
pub use modes::Autopilot;
pub use url::{LinkError, LinkUrl};
