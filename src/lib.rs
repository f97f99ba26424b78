//! emloc: find a still (or moving) radio emitter from the complex samples
//! that moving receivers record, with a particle filter, offline or as a
//! streaming service over zenoh.
//!
//! The crate follows the paper (`../shared/paper.md`). Its folders are
//! layers, and imports go down only: `tools -> service -> eval -> filter
//! -> model` (`tests/layers.rs` checks the `use` lines; `filter` also
//! never names the file schema, [`model::scenario`]).
//!
//! | layer | module | what it holds | paper |
//! |---|---|---|---|
//! | model | [`model::scenario`] | the TOML schema, validation, one-line errors | Tables 1-2, Sect. 5.1 |
//! | | [`model::geodetic`] | the local east-north-up frame about a WGS 84 origin | |
//! | | [`model::propagation`] | emitter, receiver tracks, the received sample | Eq. 1-5 |
//! | | [`model::measurement`] | the measurement model and its log-likelihoods | Eq. 7-8 |
//! | | [`model::motion`] | still, random walk, constant velocity | Eq. 6 |
//! | | [`model::simulate`] | simulated receivers: noise, phase and frequency offsets, position errors; the seeds; the complex envelope as IQ | Eq. 5, Sect. 5.1 |
//! | | [`model::impairments`] | the errors of real radios: gain, shadowing, two-ray ground reflection, oscillator noise and drift, GNSS noise, interference, bursts | |
//! | | [`model::tone`] | the tone fit: the complex envelope at t_k from the IQ around it (physical phase model) | |
//! | filter | [`filter`] | particles (struct of arrays), prediction, resampling, methods, estimate | Sect. 4.3, Algorithm 1 |
//! | | [`filter::kernel`] | vector reductions, and the vectorised Eq. 8 pass (runtime SIMD dispatch) | Eq. 8 |
//! | | [`filter::phase`] | the phase stages' likelihood (differences, nuisances marginalised) | |
//! | eval | [`eval::setup`] | a scenario made into a filter: the one path of twin and daemon | |
//! | | [`eval::twin`] | the identical-twin experiment | Sect. 5 |
//! | | [`eval::metrics`] | RMSE and the final-error statistics | Eq. 9 |
//! | | [`eval::crlb`] | the Cramér-Rao bound of a geometry (static, moving, per stage) | |
//! | | [`eval::baselines`] | classical RSS baselines: least squares, ML grid | Sect. 1 |
//! | | [`eval::report`] | `emloc report`: docs/ACCURACY.md | Eq. 9 |
//! | | [`eval::figures`] | `emloc twin --plot`: the paper's Figs. 2-4 (PNG and SVG) from one run | Figs. 2-4 |
//! | | [`eval::plotting`] | what every plot shares: embedded font, km axes, labelled log ticks, legend strips | |
//! | service | [`service::wire`] | sample, estimate, health and truth messages; bincode and JSON (docs/WIRE.md) | |
//! | | [`service::keys`] | every zenoh key expression, in one place | |
//! | | [`service::transport`] | the zenoh session, publishers, subscribers (the only zenoh user) | |
//! | | [`service::daemon`] | the filter daemon: admission, ticks, receiver judgement, the filter task, the fair pool of filter threads many scenarios share, declarations, failover | Algorithm 1, streaming |
//! | | [`service::receiver`] | a drone receiver task: simulated, from a SigMF recording, or live rtl_tcp | Eq. 5 + noise |
//! | | [`service::sigmf`] | SigMF 1.x metadata types, the windowed data reader, the writer | |
//! | | [`service::iq`] | a SigMF recording made into tick samples (tone fit, track, measured noise) | |
//! | | [`service::track`] | receiver tracks from GPX, CSV or capture geolocations, interpolated | |
//! | | [`service::rtl_tcp`] | the rtl_tcp protocol, a reconnecting bounded reader, tick windows of a live stream | |
//! | | [`service::sigmf_twin`] | `emloc twin --sigmf`: the twin's receivers written as SigMF IQ | |
//! | | [`service::position`] | receiver positions from MAVLink (UDP) and gpsd, interpolated to the ticks | |
//! | | [`service::watch`] | printing live estimates (`emloc watch`) | |
//! | | [`service::recording`] | recordings: the MCAP layout, writer, reader of cut files; the twin recorded | |
//! | | [`service::geo`] | an estimate on the Earth: lat/lon/height and the covariance in the ENU frame at the estimate | |
//! | | [`service::foxglove`] | an estimate as Foxglove's `foxglove.LocationFix`, for the recordings | |
//! | | [`service::record`] | `emloc record` and `emloc replay` over zenoh | |
//! | tools | [`tools::cli`] | what the binaries share: flags, tracing, runtime, signals | |
//! | | [`tools::filterd`] | `emloc-filterd`'s flags: scenario files and directories, seeds, checkpoints, the pool | |
//! | | [`tools::declare`] | `emloc declare`: start a scenario on a running daemon | |
//! | | [`tools::demo`] | the five-process loopback demo (`emloc demo`) | Sect. 5, streamed |
//! | | [`tools::loadtest`] | `emloc loadtest`: the daemon process under load | |
//! | | [`tools::bench`](mod@tools::bench) | `emloc bench`: speed, threads, latency, memory | |
//! | | [`tools::export`] | `emloc export`: GeoJSON, KML, CSV, GPX of estimates and tracks | |
//! | | [`tools::tak`] | `emloc tak`: estimates as Cursor-on-Target events over UDP or TCP (docs/TAK.md) | |
//! | | [`tools::record`](mod@tools::record) | the flags of `emloc record` and `emloc replay` | |
//! | | [`tools::web`] | `emloc web`: the live map page (axum, Server-Sent Events); offline MBTiles and z/x/y tiles ([`tools::web::tiles`]) | |
//! | | [`tools::router`] | `emloc router`: a zenoh router, for a mesh over several hosts | |
//!
//! The filter is a pure function of its inputs: no I/O, no clock, an
//! injected seeded RNG, and a state that serialises whole.

#![allow(clippy::needless_range_loop)] // numeric code indexes several arrays at once

pub mod eval;
pub mod filter;
pub mod model;
pub mod service;
pub mod tools;
