//! Data sets: the domain-pair layout, builders for fonts and furniture.
