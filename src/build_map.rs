//! Map building (being written).
