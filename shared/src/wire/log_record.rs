//! The binary headers as records of a run log (MCAP): their fields in
//! order, little-endian, then the payload.

use super::{BatchHeader, PolicyHeader, WireError, MAX_POLICY_DIMS, PROTOCOL_VERSION};

/// The oldest protocol version whose batch header has this build's layout.
/// The versions since changed only the small messages, which a run log keeps
/// as JSON (new fields read as their defaults), so logs written by any of
/// them stay readable (`cdp plot`, `cdp replay`). Set it to
/// [`PROTOCOL_VERSION`] whenever [`BatchHeader`]'s fields change.
pub const BATCH_LAYOUT_SINCE: u32 = 6;

/// The headers as log records (MCAP, `deploy/runlog`): every field in
/// declaration order, little-endian, no padding, then the `[f32]` payload
/// little-endian. [`LogRecord::FIELDS`] names them for the log's schema.
pub trait LogRecord: Sized {
    /// (name, type) of each field in order; types are `u32`, `u64`, `f32`, `u32[N]`.
    const FIELDS: &'static [(&'static str, &'static str)];
    /// Bytes of the header part.
    const BYTES: usize;
    fn put(&self, out: &mut Vec<u8>);
    fn take(bytes: &[u8]) -> Result<Self, WireError>;

    /// Header and payload as one record.
    fn record(&self, payload: &[f32]) -> Vec<u8> {
        let mut out = Vec::with_capacity(Self::BYTES + 4 * payload.len());
        self.put(&mut out);
        for w in payload {
            out.extend_from_slice(&w.to_le_bytes());
        }
        out
    }

    /// A record's header and its payload words.
    fn split_record(bytes: &[u8]) -> Result<(Self, Vec<f32>), WireError> {
        let head = Self::take(bytes)?;
        let rest = &bytes[Self::BYTES..];
        if rest.len() % 4 != 0 {
            return Err(WireError::Decode(format!("payload of {} bytes is not whole f32 words", rest.len())));
        }
        Ok((head, rest.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()))
    }
}

/// Bytes of one [`LogRecord::FIELDS`] type.
pub fn log_field_bytes(ty: &str) -> usize {
    match ty {
        "u64" => 8,
        "u32[8]" => 4 * MAX_POLICY_DIMS,
        _ => 4,
    }
}

/// Reads little-endian fields in order.
struct Le<'a>(&'a [u8]);

impl Le<'_> {
    fn bytes<const N: usize>(&mut self) -> [u8; N] {
        let (head, rest) = self.0.split_at(N);
        self.0 = rest;
        head.try_into().expect("split_at gave N bytes")
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.bytes())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.bytes())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.bytes())
    }
}

fn need(bytes: &[u8], n: usize, what: &str) -> Result<(), WireError> {
    if bytes.len() < n {
        return Err(WireError::Decode(format!("{what} record of {} bytes, its header alone is {n}", bytes.len())));
    }
    Ok(())
}

impl LogRecord for BatchHeader {
    const FIELDS: &'static [(&'static str, &'static str)] = &[
        ("protocol", "u32"),
        ("actor", "u32"),
        ("seq", "u64"),
        ("policy_version", "u64"),
        ("count", "u32"),
        ("obs_dim", "u32"),
        ("act_dim", "u32"),
        ("state_dim", "u32"),
        ("phase", "u32"),
        ("incarnation", "u32"),
        ("skills", "u32"),
    ];
    const BYTES: usize = 52;

    fn put(&self, out: &mut Vec<u8>) {
        for w in [self.protocol, self.actor] {
            out.extend_from_slice(&w.to_le_bytes());
        }
        for w in [self.seq, self.policy_version] {
            out.extend_from_slice(&w.to_le_bytes());
        }
        for w in [self.count, self.obs_dim, self.act_dim, self.state_dim, self.phase, self.incarnation, self.skills] {
            out.extend_from_slice(&w.to_le_bytes());
        }
    }

    fn take(bytes: &[u8]) -> Result<Self, WireError> {
        need(bytes, 4, "transition batch")?;
        // The layout after the version is that version's: refuse other layouts first.
        let protocol = u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
        if !(BATCH_LAYOUT_SINCE..=PROTOCOL_VERSION).contains(&protocol) {
            return Err(WireError::Protocol { got: protocol, expected: PROTOCOL_VERSION });
        }
        need(bytes, Self::BYTES, "transition batch")?;
        let mut r = Le(bytes);
        Ok(Self {
            protocol: r.u32(),
            actor: r.u32(),
            seq: r.u64(),
            policy_version: r.u64(),
            count: r.u32(),
            obs_dim: r.u32(),
            act_dim: r.u32(),
            state_dim: r.u32(),
            phase: r.u32(),
            incarnation: r.u32(),
            skills: r.u32(),
        })
    }
}

impl LogRecord for PolicyHeader {
    const FIELDS: &'static [(&'static str, &'static str)] = &[
        ("protocol", "u32"),
        ("phase", "u32"),
        ("version", "u64"),
        ("checksum", "u64"),
        ("dims", "u32[8]"),
        ("dims_len", "u32"),
        ("act_dim", "u32"),
        ("log_std_min", "f32"),
        ("log_std_max", "f32"),
    ];
    const BYTES: usize = 72;

    fn put(&self, out: &mut Vec<u8>) {
        for w in [self.protocol, self.phase] {
            out.extend_from_slice(&w.to_le_bytes());
        }
        for w in [self.version, self.checksum] {
            out.extend_from_slice(&w.to_le_bytes());
        }
        for w in self.dims.iter().chain([&self.dims_len, &self.act_dim]) {
            out.extend_from_slice(&w.to_le_bytes());
        }
        for w in [self.log_std_min, self.log_std_max] {
            out.extend_from_slice(&w.to_le_bytes());
        }
    }

    fn take(bytes: &[u8]) -> Result<Self, WireError> {
        need(bytes, Self::BYTES, "policy weights")?;
        let mut r = Le(bytes);
        let (protocol, phase, version, checksum) = (r.u32(), r.u32(), r.u64(), r.u64());
        let mut dims = [0u32; MAX_POLICY_DIMS];
        for d in &mut dims {
            *d = r.u32();
        }
        Ok(Self { protocol, phase, version, checksum, dims, dims_len: r.u32(), act_dim: r.u32(), log_std_min: r.f32(), log_std_max: r.f32() })
    }
}
