//! efc-bus: the one crate of efc that knows iceoryx2.
//!
//! It defines the message schema of every topic ([`schema`]), their service
//! names and sizing ([`topics`]), typed publishers and subscribers that wake
//! consumers through iceoryx2 events ([`endpoint`]), the daemons' heartbeats
//! and a health monitor ([`health`]), and recording and replay of an
//! instance's traffic ([`recording`] is the file format, [`tap`] the bridge
//! between the bus and the file), and the roster of the daemons that talk on
//! it ([`roster`]); [`describe`] gives the schema as data (JSON) for other
//! languages.

pub mod clock;
pub mod describe;
pub mod endpoint;
pub mod health;
pub mod logging;
pub mod notify;
pub mod recording;
pub mod roster;
pub mod schema;
pub mod tap;
pub mod testdata;
pub mod tools;
pub mod topics;
pub mod wire;

pub use endpoint::{
    Bus, BusError, BusParams, MsgPublisher, MsgSubscriber, SlicePublisher, SliceSample,
    SliceSubscriber,
};
pub use health::{DaemonHealth, HeartbeatSender, Liveness, Monitor};
pub use roster::Daemon;
pub use schema::SCHEMA_VERSION;
pub use topics::{Sizing, Topic};
