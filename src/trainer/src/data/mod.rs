//! Data sets: the domain-pair layout, builders for fonts and furniture.
pub mod fonts;
pub mod furniture;
pub mod pairs;
