//! efc-hw: the devices of a bench behind traits, the DM writer's safety
//! logic, the photodiode sampler's integration, and the simulated bench
//! (plant optics, detector models, bus backends) that stands in for hardware.
//!
//! Each device daemon drives the device its section's `backend` names
//! ([`backend`], the factory), and a device whose calls block runs on a
//! thread of its own ([`device_thread`], [`threaded`]), so no event loop
//! ever blocks on a device. The operator's DM tools build their patterns
//! with [`dm_patterns`] and send them to the DM writer with [`dm_client`].

pub mod backend;
pub mod detectors;
pub mod device_thread;
pub mod devices;
pub mod dm_client;
pub mod dm_guard;
pub mod dm_patterns;
pub mod driver;
pub mod exposure;
pub mod hold;
pub mod integrator;
pub mod plant;
pub mod sim;
pub mod threaded;
pub mod trigger;
pub mod watch;
