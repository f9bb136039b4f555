//! The `rats` CLI end to end: one integration binary (ripgrep's `tests/tests.rs`
//! layout), one module per area, one helper module.

mod bad_input;
mod hardware;
mod house_rules;
mod rig;
mod run;
mod see;
mod sweep;
mod util;
