//! What can be wrong with a filter state handed in from outside (a
//! checkpoint): [`FilterError`], from [`super::Filter::from_state`].

/// A [`super::FilterState`] that does not fit the filter it is given to.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FilterError {
    /// A per-particle column has the wrong length.
    #[error("{field} has {got} values, the scenario's filter {want}")]
    Length {
        field: &'static str,
        got: usize,
        want: usize,
    },
    /// A column holds NaN or an infinity.
    #[error("{0} holds a number that is not finite")]
    NonFinite(&'static str),
    /// The state's columns are not the ones the filter's model has.
    #[error("{0}")]
    Columns(&'static str),
    /// No particle has a finite weight, or one is NaN.
    #[error("particles.logw holds NaN or no finite weight")]
    Weights,
    /// The filter's clock is negative or not a number.
    #[error("time {0} is not a filter time")]
    Time(f64),
    /// The random-walk scale is not a positive number.
    #[error("mcmc_scale {0} is not positive")]
    McmcScale(f64),
}
