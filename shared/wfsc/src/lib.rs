//! # efc-wfsc: wavefront sensing and control through a single-mode fiber
//!
//! The algorithm of Llop-Sayson et al. (JATIS 2019): estimate the star field
//! that couples into the fiber (the *fibxel*, x = ∫ conj(Ψ) E da) by pairwise
//! DM probing (or recursively, reading by reading, with the extended Kalman
//! filter of [`ekf`]), and null it by electric field conjugation (EFC) with the
//! model Jacobian of the overlap integral; conventional camera-pixel EFC is
//! the comparison case. Pure math on top of [`efc_optics`]: no processes,
//! files or bus. The daemons run exactly this code; [`sim`] runs it in one
//! process against a simulated truth bench.
//!
//! ```
//! use efc_wfsc::efc::EfcSolver;
//! use efc_optics::C64;
//! use nalgebra::DMatrix;
//! // One fibxel, three actuators: EFC with tiny β nulls the linear model.
//! let g = DMatrix::from_row_slice(1, 3, &[C64::new(1.0, 0.5), C64::new(-0.3, 1.0), C64::new(0.2, 0.1)]);
//! let x = [C64::new(0.02, -0.01)];
//! let u = EfcSolver::new(&g).unwrap().step(&x, -10.0, 1.0).unwrap();
//! let after = x[0] + (0..3).map(|k| g[(0, k)] * u[k]).sum::<C64>();
//! assert!(after.norm() < 1e-9);
//! ```
#![deny(missing_docs)]

pub mod drift;
pub mod efc;
pub mod ekf;
pub mod ekf_pol;
pub mod engine;
pub mod estimator;
pub mod jacobian;
pub mod jacobian_file;
pub mod metrics;
pub mod model_report;
pub mod noise;
pub mod plant;
pub mod probes;
pub mod settings;
pub mod sim;
