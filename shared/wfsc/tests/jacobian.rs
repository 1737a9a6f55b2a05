//! Adjoint-method Jacobians against central finite differences of the full
//! nonlinear model: fibxels and camera pixels, at λ0 and across a band.

use crate::common;
use common::*;
use efc_optics::{Band, Bench};
use efc_wfsc::jacobian::{Elements, pixels_in_disc};
use nalgebra::{DMatrix, DVector};

fn check(bench: &Bench, pixels: bool) {
    let mut rng = efc_optics::rng::SeededRng::new(4);
    let u = DVector::from_fn(144, |_, _| 1e-9 * rng.normal());
    let surface = bench.dm().surface(&u);
    let acts: Vec<usize> = (0..144).step_by(7).collect();
    for c in 0..bench.channels().len() {
        let el = if pixels {
            let px = pixels_in_disc(bench, [4.0, 0.0], 0.6);
            assert!(px.len() >= 10, "{} pixels", px.len());
            Elements::pixels(bench, c, &px)
        } else {
            Elements::fibxels(bench, c)
        };
        let an = el.jacobian(bench, &bench.pupil_field(c, &surface), &acts);
        let fd = el.jacobian_fd(bench, &u, &acts, 1e-11);
        let err = max_rel_error(&an, &fd);
        assert!(
            err < 1e-5,
            "channel {c}, pixels {pixels}: relative error {err:e}"
        );
    }
}

#[test]
fn fibxel_jacobian_mono_and_band() {
    check(&Bench::new(&optics(64), &Band::mono(635.0)).unwrap(), false);
    check(
        &Bench::new(&optics(64), &band(600.0, 650.0, 3)).unwrap(),
        false,
    );
}

#[test]
fn pixel_jacobian_mono_and_band() {
    check(&Bench::new(&optics(64), &Band::mono(635.0)).unwrap(), true);
    check(
        &Bench::new(&optics(64), &band(600.0, 650.0, 2)).unwrap(),
        true,
    );
}

/// The pixel elements' values equal the camera image's field at those pixels.
#[test]
fn pixel_values_equal_camera_field() {
    let bench = Bench::new(&optics(64), &Band::mono(635.0)).unwrap();
    let px = pixels_in_disc(&bench, [4.0, 0.0], 1.0);
    let el = Elements::pixels(&bench, 0, &px);
    let flat = DMatrix::zeros(64, 64);
    let e = bench.pupil_field(0, &flat);
    let vout = efc_optics::LinearOperator::forward(bench.vortex(), &e);
    let vals = el.values(&vout);
    let cam = bench.camera_field(0, &bench.coronagraph(&e));
    for (v, &(r, c)) in vals.iter().zip(&px) {
        assert!((v - cam.data[(r, c)]).norm() < 1e-10 * cam.data[(r, c)].norm().max(1e-12));
    }
}
