//! Policy weights, learner to actors: a [`PolicyHeader`] and the flat
//! weights in the order of [`PolicyShape`].

use iceoryx2::prelude::ZeroCopySend;

use super::{Phase, WireError, PROTOCOL_VERSION};

/// The most layers (sizes) a policy header can describe.
pub const MAX_POLICY_DIMS: usize = 8;

/// The fixed part of a policy-weights message (the iceoryx2 user header).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("cdp::PolicyHeader")]
pub struct PolicyHeader {
    pub protocol: u32,
    /// [`Phase::code`] of the phase these weights act in.
    pub phase: u32,
    /// Increases by one with every publish, over both phases; 0 is never sent.
    pub version: u64,
    /// [`checksum`] of the weights.
    pub checksum: u64,
    /// Layer sizes `in, hidden.., 2 * act_dim`; the first `dims_len` count.
    pub dims: [u32; MAX_POLICY_DIMS],
    pub dims_len: u32,
    pub act_dim: u32,
    pub log_std_min: f32,
    pub log_std_max: f32,
}

/// The actor network's shape: an MLP `dims[0] -> .. -> dims[n]` (ReLU between
/// layers) whose output is the mean and the raw log std of a tanh-Gaussian.
/// Its weights travel flat: for each layer the weight `[in, out]` row-major,
/// then the bias `[out]`.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyShape {
    pub dims: Vec<usize>,
    pub act_dim: usize,
    pub log_std_min: f32,
    pub log_std_max: f32,
}

impl PolicyShape {
    /// Number of f32 weights.
    pub fn words(&self) -> usize {
        self.dims.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
    }

    pub fn header(&self, phase: Phase, version: u64, weights: &[f32]) -> Result<PolicyHeader, WireError> {
        if self.dims.len() < 2 || self.dims.len() > MAX_POLICY_DIMS {
            return Err(WireError::Shape { what: "policy layer count", got: self.dims.len() as u32, expected: MAX_POLICY_DIMS as u32 });
        }
        if weights.len() != self.words() {
            return Err(WireError::Length { got: weights.len(), expected: self.words() });
        }
        let mut dims = [0u32; MAX_POLICY_DIMS];
        for (d, &v) in dims.iter_mut().zip(&self.dims) {
            *d = v as u32;
        }
        Ok(PolicyHeader {
            protocol: PROTOCOL_VERSION,
            phase: phase.code(),
            version,
            checksum: checksum(weights),
            dims,
            dims_len: self.dims.len() as u32,
            act_dim: self.act_dim as u32,
            log_std_min: self.log_std_min,
            log_std_max: self.log_std_max,
        })
    }
}

impl PolicyHeader {
    /// The shape it announces, after checking the protocol, that it fits
    /// `expected_in` inputs (obs_dim + K) and `act_dim` actions, and that
    /// `weights` are intact.
    pub fn check(&self, expected_in: usize, act_dim: usize, weights: &[f32]) -> Result<PolicyShape, WireError> {
        if self.protocol != PROTOCOL_VERSION {
            return Err(WireError::Protocol { got: self.protocol, expected: PROTOCOL_VERSION });
        }
        let n = self.dims_len as usize;
        if !(2..=MAX_POLICY_DIMS).contains(&n) {
            return Err(WireError::Shape { what: "policy layer count", got: self.dims_len, expected: MAX_POLICY_DIMS as u32 });
        }
        let shape = PolicyShape {
            dims: self.dims[..n].iter().map(|&d| d as usize).collect(),
            act_dim: self.act_dim as usize,
            log_std_min: self.log_std_min,
            log_std_max: self.log_std_max,
        };
        for (what, got, expected) in [("policy input size", shape.dims[0], expected_in), ("policy act_dim", shape.act_dim, act_dim), ("policy output size", shape.dims[n - 1], 2 * act_dim)] {
            if got != expected {
                return Err(WireError::Shape { what, got: got as u32, expected: expected as u32 });
            }
        }
        if weights.len() != shape.words() {
            return Err(WireError::Length { got: weights.len(), expected: shape.words() });
        }
        let sum = checksum(weights);
        if sum != self.checksum {
            return Err(WireError::Checksum { got: sum, expected: self.checksum });
        }
        Ok(shape)
    }
}

/// FNV-1a over the bit patterns of `words`.
pub fn checksum(words: &[f32]) -> u64 {
    words.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, w| {
        w.to_bits().to_le_bytes().iter().fold(h, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
    })
}
