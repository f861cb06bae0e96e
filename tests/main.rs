//! Integration tests of cdp, one module per capability; one test binary so
//! libtorch and MuJoCo are linked once.

mod parity;
mod binaries;
mod learning;
mod runtime;
mod runlog;
mod labeler;
mod browser;
mod hosts;
