//! The key that signs the opaque rollout states of the stateless `/act` route, so a client
//! can hold its state between steps but not forge one.
//!
//! A sealed state is `base64url(payload) "." base64url(mac)` (no padding), where `payload` is
//! the state's JSON and `mac` is HMAC-SHA256 under the key of the policy id (8 bytes, little
//! endian) followed by the payload. The key is kept in the data directory, so states outlive
//! a restart.

use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use base64::Engine;
use hmac::{Hmac, Mac};
use rand::RngCore;
use sha2::Sha256;

use super::{Error, Result};
use crate::domain::FieldError;
use crate::learn::RolloutState;

type HmacSha256 = Hmac<Sha256>;

/// The 32-byte key of the states' MAC.
pub struct StateKey([u8; 32]);

impl StateKey {
    pub fn random() -> StateKey {
        let mut k = [0u8; 32];
        rand::rng().fill_bytes(&mut k);
        StateKey(k)
    }

    /// Reads `<data_dir>/state.key`, making it (mode 0600) on first use.
    pub fn load_or_create(data_dir: &std::path::Path) -> anyhow::Result<StateKey> {
        let path = data_dir.join("state.key");
        match std::fs::read(&path) {
            Ok(bytes) if bytes.len() == 32 => {
                let mut k = [0u8; 32];
                k.copy_from_slice(&bytes);
                Ok(StateKey(k))
            }
            Ok(_) => anyhow::bail!("{} is not a 32-byte key", path.display()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let key = StateKey::random();
                crate::store::write_private(&path, &key.0)?;
                Ok(key)
            }
            Err(e) => Err(e.into()),
        }
    }

    /// The MAC, fed with what it covers.
    fn mac(&self, policy_id: i64, payload: &[u8]) -> HmacSha256 {
        let mut mac = HmacSha256::new_from_slice(&self.0).expect("HMAC takes a key of any size");
        mac.update(&policy_id.to_le_bytes());
        mac.update(payload);
        mac
    }

    /// The state as an opaque string bound to the policy.
    pub fn seal(&self, policy_id: i64, state: &RolloutState) -> String {
        let payload = serde_json::to_vec(state).expect("a rollout state serialises");
        let mac = self.mac(policy_id, &payload).finalize().into_bytes();
        format!(
            "{}.{}",
            URL_SAFE_NO_PAD.encode(&payload),
            URL_SAFE_NO_PAD.encode(mac)
        )
    }

    /// The state back (the MAC compared in constant time); invalid at `/state` unless this
    /// key sealed it for this policy.
    pub fn open(&self, policy_id: i64, sealed: &str) -> Result<RolloutState> {
        let bad = || {
            Error::Invalid(FieldError::new(
                "/state",
                format!("not a state this server issued for policy {policy_id}"),
            ))
        };
        let (p, m) = sealed.split_once('.').ok_or_else(bad)?;
        let payload = URL_SAFE_NO_PAD.decode(p).map_err(|_| bad())?;
        let mac = URL_SAFE_NO_PAD.decode(m).map_err(|_| bad())?;
        self.mac(policy_id, &payload)
            .verify_slice(&mac)
            .map_err(|_| bad())?;
        serde_json::from_slice(&payload).map_err(|_| bad())
    }
}

#[cfg(test)]
mod tests {
    use sha2::Digest;

    use super::*;

    fn state() -> RolloutState {
        RolloutState::Reactive {
            task: vec![3.0],
            steps: 2,
            done: false,
        }
    }

    fn pointer(e: Error) -> String {
        match e {
            Error::Invalid(f) => f.pointer,
            other => panic!("{other:?}"),
        }
    }

    /// The MAC as the previous binaries computed it, by hand (RFC 2104 over SHA-256 with the
    /// 32-byte key zero-padded to the 64-byte block).
    fn hand_written_mac(key: &[u8; 32], policy_id: i64, payload: &[u8]) -> [u8; 32] {
        let mut k = [0u8; 64];
        k[..32].copy_from_slice(key);
        let ipad: Vec<u8> = k.iter().map(|b| b ^ 0x36).collect();
        let opad: Vec<u8> = k.iter().map(|b| b ^ 0x5c).collect();
        let inner = Sha256::new()
            .chain_update(&ipad)
            .chain_update(policy_id.to_le_bytes())
            .chain_update(payload)
            .finalize();
        Sha256::new()
            .chain_update(&opad)
            .chain_update(inner)
            .finalize()
            .into()
    }

    /// A state sealed by the previous binaries, from their algorithm.
    fn sealed_by_the_previous_binary(key: &StateKey, policy_id: i64, s: &RolloutState) -> String {
        let payload = serde_json::to_vec(s).unwrap();
        let mac = hand_written_mac(&key.0, policy_id, &payload);
        format!(
            "{}.{}",
            URL_SAFE_NO_PAD.encode(&payload),
            URL_SAFE_NO_PAD.encode(mac)
        )
    }

    #[test]
    fn sealed_states_open_only_for_their_policy_and_untouched() {
        let key = StateKey::random();
        let sealed = key.seal(7, &state());
        assert_eq!(key.open(7, &sealed).unwrap(), state());
        assert_eq!(pointer(key.open(8, &sealed).unwrap_err()), "/state");
        let mut tampered = sealed.clone().into_bytes();
        tampered[3] ^= 1;
        assert!(key
            .open(7, std::str::from_utf8(&tampered).unwrap())
            .is_err());
        assert!(StateKey::random().open(7, &sealed).is_err());
        let (payload, mac) = sealed.split_once('.').unwrap();
        assert!(key.open(7, payload).is_err(), "no MAC");
        assert!(
            key.open(7, &format!("{payload}.{}", &mac[..20])).is_err(),
            "a cut MAC"
        );
    }

    #[test]
    fn states_sealed_by_the_previous_binary_open_and_seal_to_the_same_string() {
        for (key, policy_id) in [([0u8; 32], 1), ([0xa5; 32], -3), ([7; 32], i64::MAX)] {
            let key = StateKey(key);
            for s in [
                state(),
                RolloutState::Recurrent {
                    task: vec![1.0, -2.5],
                    h: vec![0.25; 4],
                    c: vec![-0.5; 4],
                    prev_action: Some(2),
                    steps: 9,
                    done: false,
                },
            ] {
                let old = sealed_by_the_previous_binary(&key, policy_id, &s);
                assert_eq!(key.seal(policy_id, &s), old);
                assert_eq!(key.open(policy_id, &old).unwrap(), s);
            }
        }
    }

    #[test]
    fn the_key_file_is_made_once_and_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let first = StateKey::load_or_create(dir.path()).unwrap();
        let sealed = first.seal(1, &state());
        let again = StateKey::load_or_create(dir.path()).unwrap();
        assert_eq!(again.open(1, &sealed).unwrap(), state());
        std::fs::write(dir.path().join("state.key"), b"short").unwrap();
        assert!(StateKey::load_or_create(dir.path()).is_err());
    }
}
