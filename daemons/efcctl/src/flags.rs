//! Value parsers of efcctl's numeric flags ([`efc_runtime::flags`]).

pub use efc_runtime::flags::*;
