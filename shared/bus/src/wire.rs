//! Enums carried on the wire as a `u32`: [`wire_enum!`] declares one with
//! its values, `ALL` (every value, in wire order), `from_u32` and
//! `TryFrom<u32>` (the error is the unknown value).

/// Declares a `#[repr(u32)]` enum whose variants have explicit wire values
/// `0, 1, 2, …` in order, with `ALL`, `from_u32` and `TryFrom<u32>`.
///
/// ```
/// efc_bus::wire_enum! {
///     /// A colour.
///     pub enum Colour {
///         /// Red.
///         Red = 0,
///         /// Blue.
///         Blue = 1,
///     }
/// }
/// assert_eq!(Colour::try_from(1), Ok(Colour::Blue));
/// assert_eq!(Colour::try_from(2), Err(2));
/// assert_eq!(Colour::ALL, [Colour::Red, Colour::Blue]);
/// ```
#[macro_export]
macro_rules! wire_enum {
    (
        $(#[$meta:meta])*
        pub enum $name:ident {
            $( $(#[$vmeta:meta])* $variant:ident = $value:literal ),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        #[repr(u32)]
        pub enum $name {
            $( $(#[$vmeta])* $variant = $value ),+
        }

        impl $name {
            /// Every value, in wire order.
            pub const ALL: [$name; [$(stringify!($variant)),+].len()] = [$($name::$variant),+];

            /// The value of wire number `v`, if valid.
            pub fn from_u32(v: u32) -> Option<Self> {
                Self::ALL.iter().copied().find(|x| *x as u32 == v)
            }
        }

        impl TryFrom<u32> for $name {
            type Error = u32;

            /// The value of wire number `v`; `Err(v)` if it is none.
            fn try_from(v: u32) -> Result<Self, u32> {
                Self::from_u32(v).ok_or(v)
            }
        }
    };
}
