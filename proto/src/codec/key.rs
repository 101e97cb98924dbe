//! Gateway keys: the HMAC-SHA256 state that seals and verifies every datagram.

use std::fmt;
use std::str::FromStr;

use hmac::{Hmac, Mac};
use sha2::Sha256;

use super::{MAC_LEN, MAX_KEY_LEN, MIN_KEY_LEN};

type HmacSha256 = Hmac<Sha256>;

/// A gateway's HMAC-SHA256 key, from the facility file's `key_hex`.
///
/// Holds the keyed HMAC state rather than the raw key, which saves re-keying per datagram.
/// Its `Debug` output never shows key material, so a key can sit in a logged config struct.
#[derive(Clone)]
pub struct GatewayKey {
    mac: HmacSha256,
}

/// Why a key is refused. The messages never quote the key, not even one digit of it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    /// The hex string has an odd number of digits.
    #[error("key_hex has an odd number of hex digits")]
    OddLength,
    /// The hex string has a character that is not a hex digit.
    #[error("key_hex has a character that is not a hex digit at position {0}")]
    NotHex(usize),
    /// The key is shorter than [`MIN_KEY_LEN`].
    #[error("key is {0} bytes long, at least 16 bytes (32 hex digits) are required")]
    TooShort(usize),
    /// The key is longer than [`MAX_KEY_LEN`].
    #[error("key is {0} bytes long, at most 64 bytes (128 hex digits) are allowed")]
    TooLong(usize),
}

impl GatewayKey {
    /// A key from its hex form (upper or lower case, no separators).
    ///
    /// # Errors
    /// [`KeyError`] for bad hex or a bad length.
    pub fn from_hex(key_hex: &str) -> Result<Self, KeyError> {
        let bytes = hex::decode(key_hex).map_err(|e| match e {
            hex::FromHexError::InvalidHexCharacter { index, .. } => KeyError::NotHex(index),
            hex::FromHexError::OddLength | hex::FromHexError::InvalidStringLength => {
                KeyError::OddLength
            }
        })?;
        Self::from_bytes(&bytes)
    }

    /// A key from raw bytes.
    ///
    /// # Errors
    /// [`KeyError::TooShort`] / [`KeyError::TooLong`] outside 16..=64 bytes.
    pub fn from_bytes(key: &[u8]) -> Result<Self, KeyError> {
        if key.len() < MIN_KEY_LEN {
            return Err(KeyError::TooShort(key.len()));
        }
        if key.len() > MAX_KEY_LEN {
            return Err(KeyError::TooLong(key.len()));
        }
        // HMAC takes keys of any length, so this cannot fail; map it anyway rather than unwrap.
        let mac = HmacSha256::new_from_slice(key).map_err(|_| KeyError::TooLong(key.len()))?;
        Ok(Self { mac })
    }

    /// HMAC-SHA256 of `bytes` under this key: the trailer of a datagram whose other bytes are
    /// `bytes`. Public so that tests and other implementations can build datagrams by hand.
    #[must_use]
    pub fn mac(&self, bytes: &[u8]) -> [u8; MAC_LEN] {
        let mut m = self.mac.clone();
        m.update(bytes);
        m.finalize().into_bytes().into()
    }

    /// Whether `mac` is the MAC of `bytes`, compared in constant time (`hmac`'s
    /// `verify_slice`), so response timing does not reveal how much of a forgery was right.
    pub(super) fn verify(&self, bytes: &[u8], mac: &[u8]) -> bool {
        let mut m = self.mac.clone();
        m.update(bytes);
        m.verify_slice(mac).is_ok()
    }
}

impl fmt::Debug for GatewayKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("GatewayKey(<redacted>)")
    }
}

impl FromStr for GatewayKey {
    type Err = KeyError;
    fn from_str(s: &str) -> Result<Self, KeyError> {
        Self::from_hex(s)
    }
}
