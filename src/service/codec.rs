//! The protobuf codecs of the air2 API. [`ApiCodec`] (the generated clients'
//! and test servers'): tonic-prost's, except that a message that does not
//! decode is INVALID_ARGUMENT, not INTERNAL. [`EncodedCodec`] (the
//! service's): requests stay in their wire form until the pipeline has
//! admitted and counted them.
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

/// A request message still in its wire form: the service decodes it after
/// admission, on the blocking pool, once `scene::wire` has counted what it
/// holds (decoding first would let one request allocate many times its
/// size before any limit applies).
pub struct Encoded<M> {
    bytes: bytes::Bytes,
    _message: PhantomData<fn() -> M>,
}

impl<M> std::fmt::Debug for Encoded<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Encoded").field("len", &self.bytes.len()).finish()
    }
}

impl<M: Message + Default> Encoded<M> {
    pub fn new(bytes: bytes::Bytes) -> Self {
        Self { bytes, _message: PhantomData }
    }

    /// Encodes `message` (tests and in-process callers).
    pub fn from_message(message: &M) -> Self {
        Self::new(message.encode_to_vec().into())
    }

    pub fn bytes(&self) -> &bytes::Bytes {
        &self.bytes
    }

    /// Decodes the message; the error names what failed, like the codec's.
    pub fn decode(&self) -> Result<M, Status> {
        M::decode(&self.bytes[..]).map_err(|e| Status::invalid_argument(format!("request does not decode: {e}")))
    }
}

/// The codec of the service's own routes: requests stay encoded
/// ([`Encoded`]), responses are encoded as tonic-prost does.
#[derive(Debug, Clone)]
pub struct EncodedCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for EncodedCodec<T, U> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

impl<T, U> Codec for EncodedCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = Encoded<U>;
    type Encoder = ProstEncoder<T>;
    type Decoder = EncodedDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstCodec::<T, U>::raw_encoder(BufferSettings::default())
    }

    fn decoder(&mut self) -> Self::Decoder {
        EncodedDecoder(PhantomData)
    }
}

#[derive(Debug, Clone)]
pub struct EncodedDecoder<U>(PhantomData<U>);

impl<U: Message + Default> Decoder for EncodedDecoder<U> {
    type Item = Encoded<U>;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<Encoded<U>>, Status> {
        use bytes::Buf;
        // The frame's bytes, split off tonic's buffer (no copy when the
        // frame is contiguous, which one unary message is).
        Ok(Some(Encoded::new(buf.copy_to_bytes(buf.remaining()))))
    }
}
