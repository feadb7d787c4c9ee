//! Generated types and stubs of `cvp.planner.v1` (proto/cvp/planner/v1/planner.proto).

pub mod v1 {
    tonic::include_proto!("cvp.planner.v1");
}

/// Encoded file descriptor set, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("cvp_descriptor");

pub use v1::*;
