//! The cdp learner: everything that trains networks.
//!
//! - [`device`]: which libtorch device to compute on.

pub mod device;
