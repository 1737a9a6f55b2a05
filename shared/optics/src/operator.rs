//! The linear-operator abstraction every optical element implements, and the
//! composite that chains elements into a train.
//!
//! An element maps a field (or actuator vector) to another linearly; its
//! adjoint is defined with respect to the area-weighted inner product of each
//! plane (⟨a, b⟩ = ∫ conj(a) b da), so that ⟨A x, y⟩ = ⟨x, Aᴴ y⟩ holds for the
//! continuous operators the discrete ones approximate.
//!
//! A train is a composition [`Then`]: `a.then(b)` applies `a`, then `b`, and
//! its adjoint is `b`'s adjoint, then `a`'s (the chain run backwards), so a
//! Jacobian is the same list of elements as the forward model (see
//! [`crate::chain`]). Elements are borrowed into a train (`&T` is an
//! operator wherever `T` is), so building one costs nothing.
//!
//! ```
//! use efc_optics::{C64, Grid, LinearOperator, Mft, dot_test};
//! use efc_optics::stops::{Stop, circle};
//! let pupil = Grid::pupil(32);
//! let stop = Stop::new(pupil, circle(&pupil, 0.9, 0.0, 0.0));
//! let focal = Grid::centered(24, 0.5);
//! let mft = Mft::new(pupil, focal, 1.0);
//! // Pupil → Lyot stop → focal plane; its adjoint runs the chain backwards.
//! let train = (&stop).then(&mft);
//! let x = pupil.field(|x, y| C64::new(x + 1.0, y));
//! let y = focal.field(|x, y| C64::new(y, x - 0.5));
//! assert!(dot_test(&train, &x, &y) < 1e-12);
//! ```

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

    /// [`LinearOperator::forward`] of a value the caller gives up; an element
    /// that can work in place (a mask) overrides it to reuse the storage.
    fn forward_owned(&self, x: Self::Domain) -> Self::Range {
        self.forward(&x)
    }

    /// [`LinearOperator::adjoint`] of a value the caller gives up (see
    /// [`LinearOperator::forward_owned`]).
    fn adjoint_owned(&self, y: Self::Range) -> Self::Domain {
        self.adjoint(&y)
    }

    /// The composite: `self`, then `next` (adjoint: `next`'s, then `self`'s).
    fn then<B>(self, next: B) -> Then<Self, B>
    where
        Self: Sized,
        B: LinearOperator<Domain = Self::Range>,
    {
        Then {
            first: self,
            second: next,
        }
    }
}

/// A borrowed element is the same operator, so trains borrow the bench's parts.
impl<T: LinearOperator + ?Sized> LinearOperator for &T {
    type Domain = T::Domain;
    type Range = T::Range;

    fn forward(&self, x: &Self::Domain) -> Self::Range {
        (**self).forward(x)
    }

    fn adjoint(&self, y: &Self::Range) -> Self::Domain {
        (**self).adjoint(y)
    }

    fn forward_owned(&self, x: Self::Domain) -> Self::Range {
        (**self).forward_owned(x)
    }

    fn adjoint_owned(&self, y: Self::Range) -> Self::Domain {
        (**self).adjoint_owned(y)
    }
}

/// The composite operator B ∘ A: `first`, then `second`.
///
/// Forward is A then B; the adjoint is (B A)ᴴ = Aᴴ Bᴴ, B's adjoint then A's.
/// The intermediate value is handed on by value, so an in-place element
/// allocates nothing.
#[derive(Clone, Copy, Debug)]
pub struct Then<A, B> {
    /// The element applied first (nearer the source).
    pub first: A,
    /// The element applied second (nearer the detector).
    pub second: B,
}

impl<A, B> Then<A, B>
where
    A: LinearOperator,
    B: LinearOperator<Domain = A::Range>,
{
    /// The adjoint in two stages: (Bᴴ y, Aᴴ Bᴴ y), the value between the two
    /// elements and the whole adjoint (a back-propagated mode in both planes).
    pub fn adjoint_stages(&self, y: &B::Range) -> (A::Range, A::Domain) {
        let mid = self.second.adjoint(y);
        let out = self.first.adjoint(&mid);
        (mid, out)
    }
}

impl<A, B> LinearOperator for Then<A, B>
where
    A: LinearOperator,
    B: LinearOperator<Domain = A::Range>,
{
    type Domain = A::Domain;
    type Range = B::Range;

    fn forward(&self, x: &A::Domain) -> B::Range {
        self.second.forward_owned(self.first.forward(x))
    }

    fn adjoint(&self, y: &B::Range) -> A::Domain {
        self.first.adjoint_owned(self.second.adjoint(y))
    }

    fn forward_owned(&self, x: A::Domain) -> B::Range {
        self.second.forward_owned(self.first.forward_owned(x))
    }

    fn adjoint_owned(&self, y: B::Range) -> A::Domain {
        self.first.adjoint_owned(self.second.adjoint_owned(y))
    }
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

/// Scalars (a functional's value, such as a fibxel): ⟨a, b⟩ = conj(a) b.
impl InnerProduct for C64 {
    fn inner(&self, other: &Self) -> C64 {
        self.conj() * other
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Grid;
    use crate::mft::Mft;
    use crate::rng::SeededRng;

    /// A chain of two MFTs (pupil → focal → another pupil-like plane) passes
    /// the dot-product test, and its adjoint is exactly the two adjoints in
    /// reverse order, with the intermediate value of `adjoint_stages`.
    #[test]
    fn composite_adjoint_is_the_chain_reversed() {
        let pupil = Grid::pupil(24);
        let focal = Grid::centered(20, 0.6);
        let other = Grid::centered(16, 0.05);
        let a = Mft::new(pupil, focal, 1.1);
        let b = Mft::new(other, focal, 0.9);
        // b maps `other` → focal; chain a with bᴴ (focal → `other`).
        let back = Adjoint(&b);
        let train = (&a).then(&back);
        let mut rng = SeededRng::new(1);
        let (x, y) = (rng.complex_field(pupil), rng.complex_field(other));
        let rel = dot_test(&train, &x, &y);
        assert!(rel < 1e-12, "dot test {rel:e}");
        let by_hand = a.adjoint(&back.adjoint(&y));
        let (mid, whole) = train.adjoint_stages(&y);
        assert_eq!(mid, back.adjoint(&y));
        assert_eq!(whole, by_hand);
        assert_eq!(train.adjoint(&y), by_hand);
        assert_eq!(train.forward(&x), back.forward(&a.forward(&x)));
    }

    /// The adjoint of an operator, as an operator (test helper).
    struct Adjoint<'a>(&'a Mft);

    impl LinearOperator for Adjoint<'_> {
        type Domain = Field;
        type Range = Field;
        fn forward(&self, x: &Field) -> Field {
            self.0.adjoint(x)
        }
        fn adjoint(&self, y: &Field) -> Field {
            self.0.forward(y)
        }
    }

    /// The scalar inner product is conjugate-linear in its first argument.
    #[test]
    fn scalar_inner_product() {
        let (a, b) = (C64::new(1.0, 2.0), C64::new(-0.5, 3.0));
        assert_eq!(a.inner(&b), a.conj() * b);
        assert_eq!(
            InnerProduct::inner(&C64::new(0.0, 1.0), &C64::new(0.0, 1.0)),
            C64::new(1.0, 0.0)
        );
    }
}
