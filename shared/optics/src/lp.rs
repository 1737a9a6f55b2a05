//! Linearly polarised (LP) modes of a weakly guiding step-index fiber.
//!
//! A fiber of core radius a and numerical aperture NA has, at wavelength λ,
//! the normalised frequency V = 2π a NA / λ. Its LP_lm mode is
//!
//! Ψ(r, φ) = N · F(r/a) · {cos lφ, sin lφ},
//! F(ρ) = J_l(u ρ) for ρ ≤ 1,  (J_l(u)/K_l(w)) · K_l(w ρ) for ρ > 1,
//!
//! with u² + w² = V² and u the m-th root (in increasing u) of the
//! characteristic equation u J_{l−1}(u)/J_l(u) = −w K_{l−1}(w)/K_l(w)
//! (Gloge 1971; for LP01, u J_1(u)/J_0(u) = w K_1(w)/K_0(w)). N normalises
//! ∫|Ψ|² da = 1 analytically (the Lommel integrals of J_l² and K_l²).
//! The mode is guided for V above its cutoff V_c: for l = 0 the (m−1)-th
//! zero of J_1 (V_c = 0 for LP01), for l ≥ 1 the m-th positive zero of
//! J_{l−1} (2.405 for LP11). Bessel functions are `puruspe`'s.
//!
//! In the focal plane the fiber's face is at the beam's focus of focal
//! ratio F#: 1 λ0/D is λ0·F# there, so the core radius is a / (λ0 F#) in
//! λ0/D, the same at every wavelength, while V (and so the mode's shape)
//! scales as 1/λ.

use crate::params::ParamError;
use puruspe::{Jn, Kn};
use serde::{Deserialize, Serialize};

/// Which of the two degenerate azimuthal variants of an LP_lm mode (l ≥ 1):
/// cos lφ ("a") or sin lφ ("b"). LP_0m is round: only `cos`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Parity {
    /// × cos(lφ), φ from the +x axis.
    #[default]
    Cos,
    /// × sin(lφ).
    Sin,
}

/// A fiber's mode other than the default Gaussian: the `mode` table of an
/// `[[optics.fibers]]` entry, e.g. `mode = { kind = "step_index",
/// core_radius_um = 2.2, na = 0.12, f_number = 4.0 }`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ModeParams {
    /// The LP_lm mode of a weakly guiding step-index fiber.
    StepIndex(StepIndexParams),
}

fn default_m() -> u32 {
    1
}

/// A step-index fiber and which of its LP modes is read.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepIndexParams {
    /// Core radius a [µm].
    pub core_radius_um: f64,
    /// Numerical aperture √(n_core² − n_clad²) [dimensionless].
    pub na: f64,
    /// Focal ratio F# of the beam focused on the fiber [dimensionless]:
    /// 1 λ0/D = λ0 · F# on the fiber's face.
    pub f_number: f64,
    /// Azimuthal order l of LP_lm (default 0).
    #[serde(default)]
    pub l: u32,
    /// Radial order m ≥ 1 of LP_lm (default 1: LP01 for l = 0).
    #[serde(default = "default_m")]
    pub m: u32,
    /// cos lφ or sin lφ (default cos; l = 0 allows only cos).
    #[serde(default)]
    pub parity: Parity,
}

/// Largest azimuthal and radial orders accepted (modes of few-mode fibers).
pub const MAX_ORDER: u32 = 20;

impl StepIndexParams {
    /// V = 2π a NA / λ at wavelength `wavelength_m` [m] [dimensionless].
    pub fn v_number(&self, wavelength_m: f64) -> f64 {
        2.0 * std::f64::consts::PI * self.core_radius_um * 1e-6 * self.na / wavelength_m
    }

    /// The core radius in the focal plane, a / (λ0 F#) [λ0/D], for
    /// λ0 = `lambda0_nm` [nm].
    pub fn core_radius_lam0_d(&self, lambda0_nm: f64) -> f64 {
        self.core_radius_um * 1e3 / (lambda0_nm * self.f_number)
    }

    /// The cutoff V of this LP_lm mode [dimensionless].
    pub fn cutoff(&self) -> f64 {
        cutoff_v(self.l, self.m)
    }

    /// The same fiber's fundamental mode LP01 (the reference for P0).
    pub fn fundamental(&self) -> StepIndexParams {
        StepIndexParams {
            l: 0,
            m: 1,
            parity: Parity::Cos,
            ..self.clone()
        }
    }

    /// Check the values (keys relative to the `mode` table).
    pub fn validate(&self) -> Result<(), ParamError> {
        let within = |key: &str, v: f64, lo: f64, hi: f64, what: &str| {
            if v.is_finite() && v > lo && v <= hi {
                Ok(())
            } else {
                Err(ParamError::new(key, format!("must be {what}, got {v}")))
            }
        };
        within(
            "core_radius_um",
            self.core_radius_um,
            0.0,
            1000.0,
            "in (0, 1000] µm",
        )?;
        within(
            "na",
            self.na,
            0.0,
            0.5,
            "in (0, 0.5] (the LP modes assume a weakly guiding fiber)",
        )?;
        within("f_number", self.f_number, 0.0, 1000.0, "in (0, 1000]")?;
        if self.l > MAX_ORDER {
            return Err(ParamError::new(
                "l",
                format!("must be ≤ {MAX_ORDER}, got {}", self.l),
            ));
        }
        if !(1..=MAX_ORDER).contains(&self.m) {
            return Err(ParamError::new(
                "m",
                format!("must be in 1..={MAX_ORDER}, got {}", self.m),
            ));
        }
        if self.l == 0 && self.parity == Parity::Sin {
            return Err(ParamError::new(
                "parity",
                "LP0m is round: only \"cos\" (sin 0φ = 0)",
            ));
        }
        Ok(())
    }

    /// Check that the mode is guided at `wavelength_m` [m]: V above the
    /// cutoff (key `mode`, relative to the fiber's table).
    pub fn check_guided(&self, wavelength_m: f64) -> Result<(), ParamError> {
        let v = self.v_number(wavelength_m);
        let vc = self.cutoff();
        if v > vc * (1.0 + 1e-9) {
            Ok(())
        } else {
            Err(ParamError::new(
                "mode",
                format!(
                    "LP{}{} is not guided at {:.2} nm: V = {v:.4} is below its cutoff V = {vc:.4}",
                    self.l,
                    self.m,
                    wavelength_m * 1e9
                ),
            ))
        }
    }
}

/// J_n(x) for any integer n (J_{−n} = (−1)^n J_n).
fn jn(n: i64, x: f64) -> f64 {
    let j = Jn(n.unsigned_abs() as u32, x);
    if n < 0 && n % 2 != 0 { -j } else { j }
}

/// K_n(x) for any integer n (K_{−n} = K_n).
fn kn(n: i64, x: f64) -> f64 {
    Kn(n.unsigned_abs() as u32, x)
}

/// Bisection of `f` on [lo, hi] where f(lo) and f(hi) differ in sign (or
/// one is 0), to the last representable bit.
fn bisect(f: impl Fn(f64) -> f64, mut lo: f64, mut hi: f64) -> f64 {
    let mut flo = f(lo);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        let fm = f(mid);
        if fm == 0.0 {
            return mid;
        }
        if (fm < 0.0) == (flo < 0.0) {
            lo = mid;
            flo = fm;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The k-th positive zero (1 ≤ k ≤ [`MAX_ORDER`]) of J_n (n ≤
/// [`MAX_ORDER`]) [dimensionless] (j_{0,1} = 2.405); NaN outside those orders.
pub fn bessel_zero(n: u32, k: u32) -> f64 {
    if n > MAX_ORDER || !(1..=MAX_ORDER).contains(&k) {
        return f64::NAN;
    }
    // McMahon: j_{n,k} ≈ (k + n/2 − 1/4) π; scan to twice that.
    let limit = 2.0 * (f64::from(k) + f64::from(n) / 2.0 + 1.0) * std::f64::consts::PI;
    let n = i64::from(n);
    let step = 0.01;
    let mut x = step;
    let mut found = 0;
    let mut prev = jn(n, x);
    while x < limit {
        let next = x + step;
        let val = jn(n, next);
        if (val < 0.0) != (prev < 0.0) {
            found += 1;
            if found == k {
                return bisect(|t| jn(n, t), x, next);
            }
        }
        x = next;
        prev = val;
    }
    f64::NAN
}

/// The cutoff V of LP_lm [dimensionless]: 0 for LP01, the (m−1)-th zero of
/// J_1 for LP_0m, the m-th positive zero of J_{l−1} for l ≥ 1 (orders up
/// to [`MAX_ORDER`]; NaN beyond).
pub fn cutoff_v(l: u32, m: u32) -> f64 {
    match (l, m) {
        (0, 0 | 1) => 0.0,
        (0, m) => bessel_zero(1, m - 1),
        (l, m) => bessel_zero(l - 1, m.max(1)),
    }
}

/// The characteristic function, divided through by J_l K_l so it has no
/// poles: g(u) = u J_{l−1}(u) K_l(w) + w K_{l−1}(w) J_l(u), over K_l(w)
/// (w = √(V² − u²)); its roots in u are those of the characteristic equation.
fn characteristic(l: i64, v: f64, u: f64) -> f64 {
    let w = (v * v - u * u).max(0.0).sqrt();
    u * jn(l - 1, u) + w * kn(l - 1, w) / kn(l, w) * jn(l, u)
}

/// An LP mode that is not guided, or whose orders are out of range.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum LpError {
    /// V is at or below the mode's cutoff.
    #[error("LP{l}{m} is not guided at V = {v:.4} (cutoff V = {cutoff:.4})")]
    NotGuided {
        /// Azimuthal order.
        l: u32,
        /// Radial order.
        m: u32,
        /// V [dimensionless].
        v: f64,
        /// Cutoff V [dimensionless].
        cutoff: f64,
    },
    /// m = 0, an order above [`MAX_ORDER`], or V not finite and positive.
    #[error(
        "LP{l}{m} at V = {v}: orders must be l ≤ {MAX_ORDER}, 1 ≤ m ≤ {MAX_ORDER}, V finite > 0"
    )]
    Invalid {
        /// Azimuthal order.
        l: u32,
        /// Radial order.
        m: u32,
        /// V [dimensionless].
        v: f64,
    },
}

/// The core parameter u [dimensionless] of LP_lm at normalised frequency
/// `v`: the m-th root of the characteristic equation in (V_c, min(V, j_{l,m})).
pub fn solve_u(l: u32, m: u32, v: f64) -> Result<f64, LpError> {
    if l > MAX_ORDER || !(1..=MAX_ORDER).contains(&m) || !(v.is_finite() && v > 0.0) {
        return Err(LpError::Invalid { l, m, v });
    }
    let cutoff = cutoff_v(l, m);
    if v <= cutoff * (1.0 + 1e-9) {
        return Err(LpError::NotGuided { l, m, v, cutoff });
    }
    // u lies between the cutoff (where it equals V) and the m-th zero of
    // J_l (its limit for V → ∞); g has one sign change there. Stay a hair
    // inside both ends (w > 0 at the top, u > 0 at the bottom).
    let hi = v.min(bessel_zero(l, m)) * (1.0 - 1e-13);
    let lo = if cutoff > 0.0 {
        cutoff * (1.0 + 1e-13)
    } else {
        1e-300
    };
    let li = i64::from(l);
    let g = |u: f64| characteristic(li, v, u);
    // Scan for the first sign change (robust against a near-zero end).
    let steps = 512;
    let mut a = lo;
    let mut ga = g(a);
    for k in 1..=steps {
        let b = lo + (hi - lo) * k as f64 / steps as f64;
        let gb = g(b);
        if ga == 0.0 {
            return Ok(a);
        }
        if (gb < 0.0) != (ga < 0.0) || gb == 0.0 {
            return Ok(bisect(g, a, b));
        }
        a = b;
        ga = gb;
    }
    Err(LpError::NotGuided { l, m, v, cutoff })
}

/// Threshold of the sampling window: it extends until |Ψ|² has fallen
/// below this fraction of its peak (in the K_l tail).
pub const TAIL_FRACTION: f64 = 1e-12;

/// One LP_lm mode at one V, in focal-plane units (λ0/D).
#[derive(Clone, Debug, PartialEq)]
pub struct LpMode {
    /// Azimuthal order l.
    pub l: u32,
    /// Radial order m.
    pub m: u32,
    /// cos lφ or sin lφ.
    pub parity: Parity,
    /// Normalised frequency V [dimensionless].
    pub v: f64,
    /// Core parameter u [dimensionless].
    pub u: f64,
    /// Cladding parameter w = √(V² − u²) [dimensionless].
    pub w: f64,
    /// Core radius a [λ0/D].
    pub core_radius: f64,
    /// N: Ψ = N F(r/a) cos/sin(lφ), ∫|Ψ|² da = 1 [1/(λ0/D)].
    pub norm: f64,
}

impl LpMode {
    /// Solve LP_lm at normalised frequency `v` for a core of radius
    /// `core_radius` [λ0/D].
    pub fn new(l: u32, m: u32, parity: Parity, v: f64, core_radius: f64) -> Result<Self, LpError> {
        let u = solve_u(l, m, v)?;
        let w = (v * v - u * u).sqrt();
        let li = i64::from(l);
        let ju = jn(li, u);
        let kw = kn(li, w);
        // ∫_0^∞ F(ρ)² ρ dρ by the Lommel integrals: inside
        // ½[J_l² − J_{l−1}J_{l+1}](u), outside (J_l/K_l)² ½[K_{l−1}K_{l+1} − K_l²](w).
        let inside = 0.5 * (ju * ju - jn(li - 1, u) * jn(li + 1, u));
        let outside = 0.5 * (ju / kw).powi(2) * (kn(li - 1, w) * kn(li + 1, w) - kw * kw);
        let angular = if l == 0 {
            2.0 * std::f64::consts::PI
        } else {
            std::f64::consts::PI
        };
        let norm = 1.0 / (core_radius * ((inside + outside) * angular).sqrt());
        Ok(LpMode {
            l,
            m,
            parity,
            v,
            u,
            w,
            core_radius,
            norm,
        })
    }

    /// The mode of `fiber` at `wavelength_m` [m], with λ0 = `lambda0_nm` [nm].
    pub fn of(
        fiber: &StepIndexParams,
        lambda0_nm: f64,
        wavelength_m: f64,
    ) -> Result<Self, LpError> {
        Self::new(
            fiber.l,
            fiber.m,
            fiber.parity,
            fiber.v_number(wavelength_m),
            fiber.core_radius_lam0_d(lambda0_nm),
        )
    }

    /// The radial profile F(ρ) at ρ = r/a [dimensionless], F continuous at ρ = 1.
    pub fn radial(&self, rho: f64) -> f64 {
        let l = i64::from(self.l);
        if rho <= 1.0 {
            jn(l, self.u * rho)
        } else {
            jn(l, self.u) / kn(l, self.w) * kn(l, self.w * rho)
        }
    }

    /// Ψ at offset (dx, dy) [λ0/D] from the core's centre [1/(λ0/D)].
    pub fn field(&self, dx: f64, dy: f64) -> f64 {
        let r = dx.hypot(dy);
        let ang = if self.l == 0 {
            1.0
        } else {
            let phi = dy.atan2(dx);
            match self.parity {
                Parity::Cos => (f64::from(self.l) * phi).cos(),
                Parity::Sin => (f64::from(self.l) * phi).sin(),
            }
        };
        self.norm * self.radial(r / self.core_radius) * ang
    }

    /// Radius [λ0/D] beyond which |Ψ|² < [`TAIL_FRACTION`] of its peak
    /// (the peak of F² lies in the core; outside F falls as K_l(wρ)).
    pub fn tail_radius(&self) -> f64 {
        let peak = (0..=400)
            .map(|k| self.radial(k as f64 / 400.0).powi(2))
            .fold(0.0, f64::max);
        let target = TAIL_FRACTION * peak;
        let below = |rho: f64| self.radial(rho).powi(2) < target;
        let mut hi = 2.0;
        while !below(hi) && hi < 1e6 {
            hi *= 2.0;
        }
        let lo = (hi / 2.0).max(1.0);
        let rho = bisect(|rho| self.radial(rho).powi(2) - target, lo.min(hi), hi);
        rho * self.core_radius
    }
}
