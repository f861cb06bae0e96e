//! The figures, as PNG (plotters, drawn with the font set-up provides):
//!
//! - [`plot`]: `cdp plot`, the paper's figures from a run log or an evaluation report;
//! - [`sweep`]: `cdp sweep`, a figure and a Markdown table from many reports,
//!   x a setting of their configuration, y a figure of their JSON (seeds as
//!   dots, mean ± sd);
//! - [`curves`]: `cdp curves`, learning curves from many reports, one line per case.
//!
//! The drawing helpers (charts, legends placed clear of the data) are
//! `plot`'s and serve all three.

pub mod curves;
pub mod plot;
pub mod sweep;
