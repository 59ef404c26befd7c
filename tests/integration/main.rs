//! Integration tests, one binary: the readers on the real data of ../shared/data, map building, the
//! pipeline stages on real scans, and the command line.

mod bnb;
mod build_map;
mod carmen;
mod cif;
mod cli;
mod common;
mod eval;
mod heading_prior;
mod localizer;
mod map_server;
mod mcl;
mod rosbag;
mod same_source;
mod triangles;
