//! The validated configuration as a compact binary blob for devices without a TOML parser.
//!
//! Layout (little-endian): `magic "DMCF"` (4) · `format version` (u16) · `payload length` (u32) ·
//! `payload` (postcard of [`DeviceConfig`]) · `CRC-32/ISO-HDLC` (u32) over everything before it.
//! Decoding checks each part in that order and says which one failed.

use crate::config::{DeviceConfig, ValidationError};
use core::fmt;

/// The four bytes every blob starts with.
pub const MAGIC: [u8; 4] = *b"DMCF";
/// The blob format this build writes and reads.
pub const FORMAT_VERSION: u16 = 1;
const HEADER_LEN: usize = 4 + 2 + 4;
const CRC_LEN: usize = 4;
/// An upper bound on the encoded size of any valid configuration.
pub const MAX_BLOB_LEN: usize = 2048;

const CRC32: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// Why a blob was refused.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum BlobError {
    /// The blob does not start with `DMCF`.
    BadMagic([u8; 4]),
    /// The blob was written by another format version.
    UnsupportedVersion {
        /// Version in the blob.
        found: u16,
        /// Version this build reads.
        supported: u16,
    },
    /// The blob is shorter or longer than its header says.
    Length {
        /// Total length implied by the header.
        declared: usize,
        /// Bytes present.
        actual: usize,
    },
    /// The checksum does not match: the blob is corrupt.
    Crc {
        /// CRC stored in the blob.
        stored: u32,
        /// CRC computed over the blob.
        computed: u32,
    },
    /// The payload is not a configuration (postcard error).
    Payload(postcard::Error),
    /// The configuration decoded but breaks a rule.
    Invalid(ValidationError),
    /// The output buffer is too small.
    BufferTooSmall,
}

impl fmt::Display for BlobError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BlobError::BadMagic(m) => write!(
                f,
                "not a DynaMind config blob (magic {m:02x?}, expected \"DMCF\")"
            ),
            BlobError::UnsupportedVersion { found, supported } => write!(
                f,
                "config blob format version {found} is not supported (this build reads version {supported})"
            ),
            BlobError::Length { declared, actual } => write!(
                f,
                "config blob is {actual} bytes but its header declares {declared}: truncated or padded"
            ),
            BlobError::Crc { stored, computed } => write!(
                f,
                "config blob CRC mismatch (stored {stored:#010x}, computed {computed:#010x}): corrupt"
            ),
            BlobError::Payload(e) => write!(f, "config blob payload does not decode: {e}"),
            BlobError::Invalid(e) => write!(f, "config blob holds an invalid config: {e}"),
            BlobError::BufferTooSmall => write!(f, "output buffer too small for the config blob"),
        }
    }
}

impl core::error::Error for BlobError {}

/// Validate `cfg` and write its blob into `out`; returns the blob's length.
pub fn encode(cfg: &DeviceConfig, out: &mut [u8]) -> Result<usize, BlobError> {
    cfg.validate().map_err(BlobError::Invalid)?;
    if out.len() < HEADER_LEN + CRC_LEN {
        return Err(BlobError::BufferTooSmall);
    }
    let payload_len = {
        let end = out.len() - CRC_LEN;
        let written = postcard::to_slice(cfg, &mut out[HEADER_LEN..end]).map_err(|e| match e {
            postcard::Error::SerializeBufferFull => BlobError::BufferTooSmall,
            e => BlobError::Payload(e),
        })?;
        written.len()
    };
    out[0..4].copy_from_slice(&MAGIC);
    out[4..6].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    out[6..10].copy_from_slice(&(payload_len as u32).to_le_bytes());
    let body = HEADER_LEN + payload_len;
    let crc = CRC32.checksum(&out[..body]);
    out[body..body + CRC_LEN].copy_from_slice(&crc.to_le_bytes());
    Ok(body + CRC_LEN)
}

/// Check and decode a blob, then validate the configuration it holds.
pub fn decode(blob: &[u8]) -> Result<DeviceConfig, BlobError> {
    if blob.len() < 4 {
        return Err(BlobError::Length {
            declared: HEADER_LEN + CRC_LEN,
            actual: blob.len(),
        });
    }
    let magic = [blob[0], blob[1], blob[2], blob[3]];
    if magic != MAGIC {
        return Err(BlobError::BadMagic(magic));
    }
    if blob.len() < HEADER_LEN + CRC_LEN {
        return Err(BlobError::Length {
            declared: HEADER_LEN + CRC_LEN,
            actual: blob.len(),
        });
    }
    let found = u16::from_le_bytes([blob[4], blob[5]]);
    if found != FORMAT_VERSION {
        return Err(BlobError::UnsupportedVersion {
            found,
            supported: FORMAT_VERSION,
        });
    }
    let payload_len = u32::from_le_bytes([blob[6], blob[7], blob[8], blob[9]]) as usize;
    let declared = HEADER_LEN
        .saturating_add(payload_len)
        .saturating_add(CRC_LEN);
    if declared != blob.len() {
        return Err(BlobError::Length {
            declared,
            actual: blob.len(),
        });
    }
    let body = HEADER_LEN + payload_len;
    let stored = u32::from_le_bytes([blob[body], blob[body + 1], blob[body + 2], blob[body + 3]]);
    let computed = CRC32.checksum(&blob[..body]);
    if stored != computed {
        return Err(BlobError::Crc { stored, computed });
    }
    let (cfg, rest): (DeviceConfig, _) =
        postcard::take_from_bytes(&blob[HEADER_LEN..body]).map_err(BlobError::Payload)?;
    if !rest.is_empty() {
        return Err(BlobError::Payload(postcard::Error::DeserializeBadEncoding));
    }
    cfg.validate().map_err(BlobError::Invalid)?;
    Ok(cfg)
}

/// Encode into a new vector (`std`).
#[cfg(feature = "std")]
pub fn to_vec(cfg: &DeviceConfig) -> Result<Vec<u8>, BlobError> {
    let mut buf = vec![0u8; MAX_BLOB_LEN];
    let n = encode(cfg, &mut buf)?;
    buf.truncate(n);
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::tests::example;

    fn blob() -> Vec<u8> {
        to_vec(&example()).unwrap()
    }

    #[test]
    fn round_trip_is_lossless() {
        let b = blob();
        assert_eq!(&b[..4], b"DMCF");
        assert_eq!(decode(&b).unwrap(), example());
    }

    #[test]
    fn each_corruption_has_its_own_error() {
        let good = blob();
        let mut b = good.clone();
        b[0] = b'X';
        assert!(matches!(decode(&b), Err(BlobError::BadMagic(_))));

        let mut b = good.clone();
        b[4] = 9;
        assert_eq!(
            decode(&b),
            Err(BlobError::UnsupportedVersion {
                found: 9,
                supported: 1
            })
        );

        let b = &good[..good.len() - 1];
        assert!(
            matches!(decode(b), Err(BlobError::Length { actual, .. }) if actual == good.len() - 1)
        );

        let mut b = good.clone();
        b[HEADER_LEN + 3] ^= 0x40;
        assert!(matches!(decode(&b), Err(BlobError::Crc { .. })));
    }

    #[test]
    fn an_invalid_config_is_not_encoded() {
        let mut c = example();
        c.control.rate_hz = 0;
        assert!(matches!(to_vec(&c), Err(BlobError::Invalid(_))));
    }

    #[test]
    fn small_buffer_is_an_error_not_a_panic() {
        let mut small = [0u8; 20];
        assert_eq!(
            encode(&example(), &mut small),
            Err(BlobError::BufferTooSmall)
        );
    }
}
