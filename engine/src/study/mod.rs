//! What a researcher does with runs: the files of a run folder ([`outputs`]), the run
//! report PNG ([`report`]), parameter sweeps and their paired comparisons and plots
//! ([`sweep`], [`sweep_paired`], [`sweep_plot`]), the paper's Table III ([`table3`]) and
//! the benchmark problems of `rats bench` ([`bench`](mod@bench)).

pub mod bench;
pub mod outputs;
pub mod report;
pub mod sweep;
pub mod sweep_paired;
pub mod sweep_plot;
pub mod table3;
