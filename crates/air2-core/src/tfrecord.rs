//! TFRecord files: the container WOMD ships its `Scenario` protos in.
//!
//! A record is `u64 length | masked crc32c(length) | data | masked crc32c(data)`,
//! all little-endian. Files may be GZIP-compressed as a whole; the reader
//! detects that from the magic bytes. Corrupt framing is reported with the
//! byte offset of the record (in the decompressed stream), never a panic, and
//! a corrupt length cannot make us allocate more than `max_record_bytes`.

use std::fs::File;
use std::io::{self, BufReader, BufWriter, Read, Write};
use std::path::Path;

use prost::Message;

use crate::proto::waymo::Scenario;

/// Records larger than this are treated as corruption (WOMD scenarios are a
/// few MB at most).
pub const DEFAULT_MAX_RECORD_BYTES: u64 = 256 << 20;

#[derive(Debug, thiserror::Error)]
pub enum TfRecordError {
    #[error("{path}: {source}")]
    Open { path: String, source: io::Error },
    #[error("record at byte {offset}: {source}")]
    Io { offset: u64, source: io::Error },
    #[error("record at byte {offset}: file ends inside the {part}")]
    Truncated { offset: u64, part: &'static str },
    #[error("record at byte {offset}: {part} checksum mismatch (stored {stored:#010x}, computed {computed:#010x})")]
    Checksum { offset: u64, part: &'static str, stored: u32, computed: u32 },
    #[error("record at byte {offset}: length {length} exceeds the limit of {limit} bytes")]
    TooLarge { offset: u64, length: u64, limit: u64 },
    #[error("record {index} at byte {offset}: not a WOMD Scenario: {source}")]
    Decode { index: usize, offset: u64, source: prost::DecodeError },
}

/// The masked CRC-32C TFRecord stores.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let c = crc32c::crc32c(data);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// Streams the records of one TFRecord file.
pub struct RecordReader<R> {
    inner: R,
    offset: u64,
    max_record_bytes: u64,
    failed: bool,
}

impl RecordReader<Box<dyn Read + Send>> {
    /// Opens a file, plain or GZIP-compressed.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, TfRecordError> {
        let path = path.as_ref();
        let open_err = |source| TfRecordError::Open { path: path.display().to_string(), source };
        let mut file = BufReader::new(File::open(path).map_err(open_err)?);
        let gzip = {
            use io::BufRead;
            let head = file.fill_buf().map_err(open_err)?;
            head.starts_with(&[0x1f, 0x8b])
        };
        let inner: Box<dyn Read + Send> =
            if gzip { Box::new(BufReader::new(flate2::read::MultiGzDecoder::new(file))) } else { Box::new(file) };
        Ok(Self::new(inner))
    }
}

impl<R: Read> RecordReader<R> {
    pub fn new(inner: R) -> Self {
        Self { inner, offset: 0, max_record_bytes: DEFAULT_MAX_RECORD_BYTES, failed: false }
    }

    pub fn with_max_record_bytes(mut self, limit: u64) -> Self {
        self.max_record_bytes = limit;
        self
    }

    /// Byte offset of the next record.
    pub fn offset(&self) -> u64 {
        self.offset
    }

    fn read_record(&mut self) -> Result<Option<Vec<u8>>, TfRecordError> {
        let offset = self.offset;
        let mut header = [0u8; 12];
        match read_full(&mut self.inner, &mut header).map_err(|source| TfRecordError::Io { offset, source })? {
            0 => return Ok(None),
            12 => {}
            _ => {
                return Err(TfRecordError::Truncated { offset, part: "header" });
            }
        }
        let length = u64::from_le_bytes(header[..8].try_into().unwrap());
        let stored = u32::from_le_bytes(header[8..].try_into().unwrap());
        let computed = masked_crc32c(&header[..8]);
        if stored != computed {
            return Err(TfRecordError::Checksum { offset, part: "length", stored, computed });
        }
        if length > self.max_record_bytes {
            return Err(TfRecordError::TooLarge { offset, length, limit: self.max_record_bytes });
        }
        // `take` grows the buffer as bytes arrive instead of trusting `length`.
        let mut data = Vec::new();
        (&mut self.inner).take(length).read_to_end(&mut data).map_err(|source| TfRecordError::Io { offset, source })?;
        if data.len() as u64 != length {
            return Err(TfRecordError::Truncated { offset, part: "data" });
        }
        let mut footer = [0u8; 4];
        if read_full(&mut self.inner, &mut footer).map_err(|source| TfRecordError::Io { offset, source })? != 4 {
            return Err(TfRecordError::Truncated { offset, part: "data checksum" });
        }
        let stored = u32::from_le_bytes(footer);
        let computed = masked_crc32c(&data);
        if stored != computed {
            return Err(TfRecordError::Checksum { offset, part: "data", stored, computed });
        }
        self.offset += 16 + length;
        Ok(Some(data))
    }
}

impl<R: Read> Iterator for RecordReader<R> {
    type Item = Result<Vec<u8>, TfRecordError>;

    /// Yields records until the end of the file; after an error, stops.
    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let r = self.read_record().transpose();
        if matches!(r, Some(Err(_))) {
            self.failed = true;
        }
        r
    }
}

/// Reads as many bytes as `buf` holds unless the stream ends first.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// Writes records with correct framing.
pub struct RecordWriter<W: Write> {
    inner: W,
}

impl RecordWriter<BufWriter<File>> {
    pub fn create(path: impl AsRef<Path>) -> io::Result<Self> {
        Ok(Self::new(BufWriter::new(File::create(path)?)))
    }
}

impl<W: Write> RecordWriter<W> {
    pub fn new(inner: W) -> Self {
        Self { inner }
    }

    pub fn write_record(&mut self, data: &[u8]) -> io::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.inner.write_all(&len)?;
        self.inner.write_all(&masked_crc32c(&len).to_le_bytes())?;
        self.inner.write_all(data)?;
        self.inner.write_all(&masked_crc32c(data).to_le_bytes())
    }

    pub fn write_scenario(&mut self, scenario: &Scenario) -> io::Result<()> {
        self.write_record(&scenario.encode_to_vec())
    }

    pub fn into_inner(mut self) -> io::Result<W> {
        self.inner.flush()?;
        Ok(self.inner)
    }
}

/// Reads every `Scenario` of a TFRecord file.
pub fn read_scenarios(path: impl AsRef<Path>) -> Result<Vec<Scenario>, TfRecordError> {
    let mut reader = RecordReader::open(path)?;
    let mut out = Vec::new();
    loop {
        let offset = reader.offset();
        match reader.next() {
            None => return Ok(out),
            Some(Err(e)) => return Err(e),
            Some(Ok(bytes)) => {
                let s = Scenario::decode(bytes.as_slice()).map_err(|source| TfRecordError::Decode {
                    index: out.len(),
                    offset,
                    source,
                })?;
                out.push(s);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_castagnoli_check_value() {
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
    }

    fn two_records() -> Vec<u8> {
        let mut w = RecordWriter::new(Vec::new());
        w.write_record(b"hello").unwrap();
        w.write_record(b"").unwrap();
        w.into_inner().unwrap()
    }

    #[test]
    fn round_trips_records() {
        let bytes = two_records();
        assert_eq!(bytes.len(), 16 + 5 + 16);
        let recs: Vec<_> = RecordReader::new(bytes.as_slice()).collect::<Result<_, _>>().unwrap();
        assert_eq!(recs, vec![b"hello".to_vec(), vec![]]);
    }

    #[test]
    fn corrupt_data_names_the_record_offset() {
        let mut bytes = two_records();
        bytes[12] ^= 1; // first payload byte
        let err = RecordReader::new(bytes.as_slice()).next().unwrap().unwrap_err();
        assert!(matches!(err, TfRecordError::Checksum { offset: 0, part: "data", .. }), "{err}");
        let mut bytes = two_records();
        bytes[21 + 3] ^= 1; // second record's length
        let mut r = RecordReader::new(bytes.as_slice());
        assert!(r.next().unwrap().is_ok());
        let err = r.next().unwrap().unwrap_err();
        assert!(matches!(err, TfRecordError::Checksum { offset: 21, part: "length", .. }), "{err}");
        assert!(r.next().is_none(), "reader stops after an error");
    }

    #[test]
    fn truncation_is_an_error_at_every_cut() {
        let bytes = two_records();
        for cut in 1..bytes.len() {
            if cut == 21 {
                continue; // a clean record boundary
            }
            let res: Result<Vec<_>, _> = RecordReader::new(&bytes[..cut]).collect();
            assert!(matches!(res, Err(TfRecordError::Truncated { .. })), "cut {cut}: {res:?}");
        }
    }

    #[test]
    fn absurd_length_is_refused_without_allocating() {
        let len = (u64::MAX / 2).to_le_bytes();
        let mut bytes = len.to_vec();
        bytes.extend(masked_crc32c(&len).to_le_bytes());
        let err = RecordReader::new(bytes.as_slice()).next().unwrap().unwrap_err();
        assert!(matches!(err, TfRecordError::TooLarge { offset: 0, .. }), "{err}");
    }

    #[test]
    fn reads_gzip_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.tfrecord.gz");
        let mut gz = flate2::write::GzEncoder::new(File::create(&path).unwrap(), flate2::Compression::fast());
        gz.write_all(&two_records()).unwrap();
        gz.finish().unwrap();
        let recs: Vec<_> = RecordReader::open(&path).unwrap().collect::<Result<_, _>>().unwrap();
        assert_eq!(recs.len(), 2);
        assert_eq!(recs[0], b"hello");
    }
}
