//! The protobuf codec of the air2 API: tonic-prost's, except that a message
//! that does not decode is INVALID_ARGUMENT, not INTERNAL.
//!
//! tonic-prost follows gRPC's status-code table, where a request that fails
//! to parse is INTERNAL. For our clients that reads as "the server broke",
//! and retry policies retry INTERNAL; a malformed request is the client's
//! bug and must not be retried, so it gets INVALID_ARGUMENT with prost's
//! message, which names the field path (`Scene.agents: invalid wire type`).
//! The generated client shares the codec; a response of ours that does not
//! decode would read INVALID_ARGUMENT there too, which only a broken server
//! could cause.

use std::marker::PhantomData;

use prost::Message;
use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic_prost::{ProstCodec, ProstEncoder};

#[derive(Debug, Clone)]
pub struct ApiCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for ApiCodec<T, U> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

impl<T, U> Codec for ApiCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = ApiDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstCodec::<T, U>::raw_encoder(BufferSettings::default())
    }

    fn decoder(&mut self) -> Self::Decoder {
        ApiDecoder(PhantomData)
    }
}

#[derive(Debug, Clone)]
pub struct ApiDecoder<U>(PhantomData<U>);

impl<U: Message + Default> Decoder for ApiDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        U::decode(buf).map(Some).map_err(|e| Status::invalid_argument(format!("request does not decode: {e}")))
    }
}
