//! The linear-operator abstraction every optical element implements.
//!
//! An element maps a field (or actuator vector) to another linearly; its
//! adjoint is defined with respect to the area-weighted inner product of each
//! plane (⟨a, b⟩ = ∫ conj(a) b da), so that ⟨A x, y⟩ = ⟨x, Aᴴ y⟩ holds for the
//! continuous operators the discrete ones approximate. Jacobians are built by
//! running the adjoint chain backwards (see [`crate::bench`]).

use crate::grid::{C64, Field};
use nalgebra::DVector;

/// A linear map with its adjoint.
pub trait LinearOperator {
    /// Input space (a pupil field, actuator heights, ...).
    type Domain;
    /// Output space.
    type Range;
    /// Apply the operator.
    fn forward(&self, x: &Self::Domain) -> Self::Range;
    /// Apply the adjoint: ⟨forward(x), y⟩ = ⟨x, adjoint(y)⟩.
    fn adjoint(&self, y: &Self::Range) -> Self::Domain;
}

/// A space with the inner product used by the adjoints.
pub trait InnerProduct {
    /// ⟨self, other⟩, conjugate-linear in `self`.
    fn inner(&self, other: &Self) -> C64;
}

impl InnerProduct for Field {
    fn inner(&self, other: &Self) -> C64 {
        Field::inner(self, other)
    }
}

impl InnerProduct for DVector<f64> {
    fn inner(&self, other: &Self) -> C64 {
        C64::new(self.dot(other), 0.0)
    }
}

impl InnerProduct for DVector<C64> {
    fn inner(&self, other: &Self) -> C64 {
        self.dotc(other)
    }
}

/// Dot-product test: |⟨A x, y⟩ − ⟨x, Aᴴ y⟩| / (|⟨A x, y⟩| + |⟨x, Aᴴ y⟩|).
/// A correct adjoint gives a value at the rounding level (≲ 1e-12).
pub fn dot_test<A>(op: &A, x: &A::Domain, y: &A::Range) -> f64
where
    A: LinearOperator,
    A::Domain: InnerProduct,
    A::Range: InnerProduct,
{
    let lhs = op.forward(x).inner(y);
    let rhs = x.inner(&op.adjoint(y));
    (lhs - rhs).norm() / (lhs.norm() + rhs.norm())
}
