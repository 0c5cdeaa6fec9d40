//! API keys as bearer tokens, stored hashed: a key file of
//! `SCOPE SHA256HEX NAME` lines. Two scopes: `read` for GETs, `write` for
//! locate, captures and jobs (write includes read). Compared in constant time.

use sha2::{Digest, Sha256};
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Scope {
    Read,
    Write,
}

impl std::str::FromStr for Scope {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "read" => Ok(Scope::Read),
            "write" => Ok(Scope::Write),
            other => Err(format!("unknown scope {other:?}: read or write")),
        }
    }
}

#[derive(Debug, Clone)]
struct Key {
    scope: Scope,
    hash: [u8; 32],
    name: String,
}

/// The loaded key file.
#[derive(Debug, Clone, Default)]
pub struct KeyStore {
    keys: Vec<Key>,
}

pub fn sha256(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

fn ct_eq(a: &[u8; 32], b: &[u8; 32]) -> bool {
    let mut d = 0u8;
    for i in 0..32 {
        d |= a[i] ^ b[i];
    }
    std::hint::black_box(d) == 0
}

impl KeyStore {
    pub fn parse(text: &str) -> Result<KeyStore, String> {
        let mut keys = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let mut parts = line.split_whitespace();
            let (Some(scope), Some(hash), Some(name)) = (parts.next(), parts.next(), parts.next())
            else {
                return Err(format!("line {}: expected `SCOPE SHA256HEX NAME`", n + 1));
            };
            let scope: Scope = scope.parse().map_err(|e| format!("line {}: {e}", n + 1))?;
            let bytes =
                hex::decode(hash).map_err(|_| format!("line {}: the hash is not hex", n + 1))?;
            let hash: [u8; 32] = bytes
                .try_into()
                .map_err(|_| format!("line {}: the hash is not 32 bytes", n + 1))?;
            keys.push(Key {
                scope,
                hash,
                name: name.to_string(),
            });
        }
        if keys.is_empty() {
            return Err("the key file holds no keys".into());
        }
        Ok(KeyStore { keys })
    }

    pub fn load(path: &Path) -> Result<KeyStore, String> {
        let text = std::fs::read_to_string(path).map_err(|e| e.to_string())?;
        KeyStore::parse(&text)
    }

    /// The scope and name of a presented token. Every key is compared, in
    /// constant time, whatever matches.
    pub fn check(&self, token: &str) -> Option<(Scope, &str)> {
        let h = sha256(token);
        let mut found: Option<&Key> = None;
        for k in &self.keys {
            if ct_eq(&k.hash, &h) {
                found = Some(k);
            }
        }
        found.map(|k| (k.scope, k.name.as_str()))
    }
}

/// A new random key and the line to add to the key file.
pub fn keygen(scope: Scope, name: &str) -> (String, String) {
    let bytes: [u8; 32] = rand::random();
    let token = format!("plk_{}", hex::encode(bytes));
    let scope_s = match scope {
        Scope::Read => "read",
        Scope::Write => "write",
    };
    let line = format!("{scope_s} {} {name}", hex::encode(sha256(&token)));
    (token, line)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_and_bad_files_are_refused() {
        let (tok, line) = keygen(Scope::Write, "gateway");
        let (rtok, rline) = keygen(Scope::Read, "console");
        let ks = KeyStore::parse(&format!("# keys\n{line}\n\n{rline}\n")).unwrap();
        assert_eq!(ks.check(&tok), Some((Scope::Write, "gateway")));
        assert_eq!(ks.check(&rtok), Some((Scope::Read, "console")));
        assert_eq!(ks.check("plk_wrong"), None);
        assert!(KeyStore::parse("admin 00 x").is_err());
        assert!(KeyStore::parse("read zz x").is_err());
        assert!(KeyStore::parse("read abcd").is_err());
        assert!(KeyStore::parse("# nothing\n").is_err());
    }
}
