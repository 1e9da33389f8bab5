//! Pictures: point clouds to PNG, contact sheets, curves.
