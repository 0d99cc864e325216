//! The one place that names what the tools read from the `cit` statistics
//! plugin's outputs (files in a run's `stats/`): a renamed table or column
//! of that plugin changes here only.

/// Per-sample time series (columns below, without the `cit.` prefix).
pub const SAMPLES: &str = "cit_samples.csv";
/// The αp PDF on blocks against Poisson and log-normal.
pub const ALPHA_PDF: &str = "cit_alpha_pdf.csv";
/// The slip along gravity conditioned on αp.
pub const SLIP: &str = "cit_slip.csv";
/// Θ conditioned on αp, on blocks.
pub const THETA: &str = "cit_theta.csv";
/// Θ conditioned on αp from the adaptive filter (eq. 3.4).
pub const ADAPTIVE_THETA: &str = "cit_adaptive_theta.csv";
/// The Lagrangian velocity correlation against separation.
pub const RDF: &str = "cit_rdf.csv";
/// The Eulerian velocity correlation.
pub const RDF_EULER: &str = "cit_rdf_euler.csv";
/// The correlation of the filtered particle velocity field.
pub const RDF_FIELD: &str = "cit_rdf_field.csv";
/// The time-averaged summary (κp, kp, ⟨Θ⟩p with intervals).
pub const SUMMARY: &str = "cit_summary.csv";

/// The `cit` statistics `mesoflow compare` averages: (column of
/// [`SAMPLES`], description).
pub const SAMPLE_COLUMNS: [(&str, &str); 6] = [
    ("cit.var_alpha_over_mean2", "cit: Var[αp]/⟨αp⟩² on blocks"),
    ("cit.ks_poisson", "cit: KS distance to Poisson"),
    ("cit.ks_lognormal", "cit: KS distance to log-normal"),
    ("cit.kappa_p", "cit: κp"),
    ("cit.k_p", "cit: kp (correlated)"),
    ("cit.theta_p", "cit: ⟨Θ⟩p (uncorrelated)"),
];
