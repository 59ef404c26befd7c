//! Integration tests, one binary: the readers on the real data of ../shared/data, map building, and
//! the command line.

mod common;
mod map_server;
