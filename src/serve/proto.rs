//! The API's messages, generated at build time from `proto/shapepose/v1/api.proto` (see
//! `build.rs`): prost types with their binary encoding and pbjson's proto3 JSON mapping.

#![allow(missing_docs, clippy::all)]

include!(concat!(env!("OUT_DIR"), "/shapepose.v1.rs"));
include!(concat!(env!("OUT_DIR"), "/shapepose.v1.serde.rs"));
