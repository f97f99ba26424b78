//! emloc: find a still (or moving) radio emitter from the complex samples
//! that moving receivers record, with a particle filter, offline or as a
//! streaming service over zenoh.
//!
//! The crate follows the paper (`../shared/paper.md`); data flow one way:
//!
//! | module | what it holds | paper |
//! |---|---|---|
//! | [`scenario`] | the TOML schema, validation, one-line errors | Tables 1-2, Sect. 5.1 |
//! | [`propagation`] | emitter, receiver tracks, the received sample | Eq. 1-5 |
//! | [`measurement`] | the measurement model and its log-likelihoods | Eq. 7-8 |
//! | [`motion`] | still, random walk, constant velocity | Eq. 6 |
//! | [`filter`] | particles (struct of arrays), resampling, methods, estimate | Sect. 4.3, Algorithm 1 |
//! | [`baselines`] | classical RSS baselines: least squares (snapshot, stacked), ML grid | Sect. 1, Eq. 9 |
//! | [`crlb`] | the Cramér-Rao bound of a scenario's geometry (static, moving) | Sect. 5.1 noise |
//! | [`kernel`] | the vectorised likelihood pass and log-sum-exp (runtime SIMD dispatch) | Eq. 8 |
//! | [`bench`](mod@bench) | `emloc bench`: fast pass vs scalar reference, threads, latency, memory | |
//! | [`loadtest`] | `emloc loadtest`: the daemon process under load on loopback: soak, latency, rate, memory | |
//! | [`report`] | `emloc report`: docs/ACCURACY.md, methods vs bound vs baselines, plots | Eq. 9 |
//! | [`twin`] | the identical-twin experiment and its scores | Sect. 5, Eq. 9 |
//! | [`wire`] | sample, estimate and truth messages; bincode and JSON (docs/WIRE.md) | Eq. 5 samples, Sect. 4.3 estimates |
//! | [`keys`] | every zenoh key expression, in one place | |
//! | [`transport`] | the zenoh session, publishers, subscribers (the only zenoh user) | |
//! | [`receiver`] | a simulated drone receiver task: `run(session, cfg, token)` | Eq. 5 + noise, Sect. 5.1 |
//! | [`daemon`] | the filter daemon: tick policy, validation, `run(session, cfg, token)` | Algorithm 1, streaming |
//! | [`health`] | receiver liveness and residual scores, divergence detection (pure) | |
//! | [`checkpoint`] | the daemon's checkpoint file: layout, atomic write, refusal | |
//! | [`watch`] | printing live estimates (`emloc watch`) | |
//! | [`demo`] | the five-process loopback demo (`emloc demo`) | Sect. 5, streamed |
//! | [`cli`] | what the binaries share: flags, tracing, runtime, signals | |
//!
//! The filter is a pure function of its inputs: no I/O, no clock, an
//! injected seeded RNG, and a state that serialises whole.

#![allow(clippy::needless_range_loop)] // numeric code indexes several arrays at once

pub mod baselines;
pub mod bench;
pub mod checkpoint;
pub mod cli;
pub mod crlb;
pub mod daemon;
pub mod demo;
pub mod filter;
pub mod health;
pub mod kernel;
pub mod keys;
pub mod loadtest;
pub mod measurement;
pub mod motion;
pub mod propagation;
pub mod receiver;
pub mod report;
pub mod scenario;
pub mod transport;
pub mod twin;
pub mod watch;
pub mod wire;
