//! wog-data's integration tests, one binary (one link of parquet + FFmpeg).

mod bad_input;
mod cli;
mod common;
mod lerobot_fixtures;
mod loader_cache;
mod mixture;
mod roundtrip;
mod samples;
