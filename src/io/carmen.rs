//! CARMEN logs (being written).
