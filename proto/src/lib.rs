//! Generated types and stubs of `cvp.planner.v1` (proto/cvp/planner/v1/planner.proto).

pub mod v1 {
    tonic::include_proto!("cvp.planner.v1");
}

/// Encoded file descriptor set, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("cvp_descriptor");

pub use v1::*;

/// A replan's warm start when `ReplanContext.warm_start_level` is unset (the proto's "Unset: 0.3";
/// docs/sampler.md, "Warm starts").
pub const DEFAULT_WARM_START_LEVEL: f32 = 0.3;

/// `google.rpc.Status` and `google.protobuf.Any`, the wire format of a status's
/// `grpc-status-details-bin` (the richer error model), for the safety gate's rejections.
pub mod rpc {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Status {
        #[prost(int32, tag = "1")]
        pub code: i32,
        #[prost(string, tag = "2")]
        pub message: String,
        #[prost(message, repeated, tag = "3")]
        pub details: Vec<Any>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Any {
        #[prost(string, tag = "1")]
        pub type_url: String,
        #[prost(bytes = "vec", tag = "2")]
        pub value: Vec<u8>,
    }
}
