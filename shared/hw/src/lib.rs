//! efc-hw: the devices of a bench behind traits, the DM writer's safety
//! logic, the photodiode sampler's integration, and the simulated bench
//! (plant optics, detector models, bus backends) that stands in for hardware.

pub mod detectors;
pub mod devices;
pub mod dm_guard;
pub mod hold;
pub mod integrator;
pub mod plant;
pub mod sim;
pub mod trigger;
pub mod watch;
