//! map_server maps (being written).
