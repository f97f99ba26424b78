//! One tick's samples into the cloud: each sample's log-likelihood added
//! to the pending column, chunk by chunk (in parallel above [`PAR_MIN`]
//! particles), with the motion of the first tick's predict fused in; the
//! best-fit check for a silent emitter.

use super::*;

/// One chunk of [`Filter::assimilate_chunks`]: its index and state, its
/// slice of pending log-likelihoods and its motion stream (when moving).
pub(in crate::filter) type ChunkWork<'a, 'b> = (
    (usize, particles::StateChunk<'a>),
    (&'b mut [f64], Option<Xoshiro256PlusPlus>),
);

impl<M, L, R> Filter<M, L, R>
where
    M: MotionModel + Clone,
    L: MeasurementModel,
    L::Prepared: Serialize,
    R: RngCore + Clone,
{
    /// [`Self::assimilate`] for several samples at once, chunk by chunk, so
    /// each chunk of particles is read from memory once for all of them.
    /// The result is the same as assimilating them one by one in order.
    pub fn assimilate_batch(&mut self, obs: &[L::Obs]) {
        self.assimilate_chunks(obs, None);
    }

    /// [`Filter::assimilate_batch`], optionally after moving each chunk by
    /// the motion model over `dt` with its stream of `rngs` (the streams
    /// [`Filter::advance_to`] would draw): one pass over memory for both,
    /// with the same arithmetic in the same order, so the same result.
    pub(in crate::filter) fn assimilate_chunks(
        &mut self,
        obs: &[L::Obs],
        predict: Option<(f64, Vec<Xoshiro256PlusPlus>)>,
    ) {
        self.settle();
        let mut prepared: Vec<L::Prepared> = obs.iter().map(|o| self.model.prepare(o)).collect();
        if let Some(cc) = self.config.consistency {
            if cc.silence {
                let mut kept = Vec::with_capacity(prepared.len());
                for s in prepared {
                    let chain = self.model.phase_chain(&s);
                    let held = match (self.silent(&s), chain) {
                        // a steady modulus is a signal, however weak: an
                        // emitter that moved away, not one that paused
                        (Some(m), Some(c)) => !self.state.monitor.note_held(c, m),
                        (Some(_), None) => true,
                        (None, c) => {
                            if let Some(c) = c {
                                self.state.monitor.note_signal(c);
                            }
                            false
                        }
                    };
                    if held {
                        self.state.monitor.open_silent += 1;
                        if let Some(c) = chain {
                            self.state.monitor.touch(c);
                        }
                    } else {
                        kept.push(s);
                    }
                }
                prepared = kept;
            }
            if cc.window > 0 {
                // rare outliers (interference) are held out, not weighed
                let mut kept = Vec::with_capacity(prepared.len());
                for s in prepared {
                    let chain = self.model.phase_chain(&s);
                    let out = chain.is_some_and(|c| {
                        self.state.monitor.may_hold_outlier(c)
                            && self.outlier(&s)
                            && self.state.monitor.last_sample(c).is_some_and(|prev| self.fits(&prev))
                    });
                    if let Some(c) = chain {
                        self.state.monitor.note_outlier(c, out);
                    }
                    if out {
                        self.state.counters.outlier_samples += 1;
                        self.state.monitor.open_outliers += 1;
                    } else {
                        kept.push(s);
                    }
                }
                prepared = kept;
            }
            for s in &prepared {
                if let Some(chain) = self.model.phase_chain(s) {
                    self.state.monitor.push(chain, *s, cc.window);
                }
            }
        }
        let n = self.state.particles.len();
        let motion_now = self.motion_now();
        let particles = &mut self.state.particles;
        let log_amp = particles.log_amp.as_deref();
        let chunks = particles::split_state(&mut particles.pos, &mut particles.vel, CHUNK);
        let (dt, rngs): (f64, Vec<Option<Xoshiro256PlusPlus>>) = match predict {
            Some((dt, r)) => (dt, r.into_iter().map(Some).collect()),
            None => (0.0, vec![None; chunks.len()]),
        };
        let model = &self.model;
        let motion = &motion_now;
        let run = |((c, mut sc), (out, rng)): ChunkWork<'_, '_>| {
            if let Some(mut rng) = rng {
                let [x, y, z] = &mut sc.pos;
                motion.predict(
                    particles::StateChunk {
                        pos: [&mut **x, &mut **y, &mut **z],
                        vel: sc.vel.as_mut().map(|[a, b, c]| [&mut **a, &mut **b, &mut **c]),
                    },
                    dt,
                    &mut rng,
                );
            }
            let r = c * CHUNK..c * CHUNK + out.len();
            let la = log_amp.map(|l| &l[r]);
            for s in &prepared {
                crate::filter::kernel::likelihood::add_log_likelihood(
                    model, s, sc.pos[0], sc.pos[1], sc.pos[2], la, out,
                );
            }
            crate::filter::kernel::max_of(out)
        };
        let maxes: Vec<f64> = if n >= PAR_MIN {
            chunks
                .into_par_iter()
                .enumerate()
                .zip(self.state.pending.par_chunks_mut(CHUNK).zip(rngs))
                .map(run)
                .collect()
        } else {
            chunks
                .into_iter()
                .enumerate()
                .zip(self.state.pending.chunks_mut(CHUNK).zip(rngs))
                .map(run)
                .collect()
        };
        if !prepared.is_empty() {
            self.state.pending_max = maxes.into_iter().fold(f64::NEG_INFINITY, f64::max);
        }
        self.state.pending_samples += prepared.len() as u32;
        self.state.counters.samples += prepared.len() as u64;
        if self.config.method == Method::ResampleMove {
            for s in prepared {
                self.state.history.push_pending(s);
            }
        }
    }

    /// Where the self-check judges the amplitude's residuals: of the mean
    /// and [`consistency::FIT_CANDIDATES`] evenly strided particles, the
    /// point whose amplitude misfit over the windows is least. On the
    /// modulus alone the posterior is wide and bent, and its mean may sit
    /// where no emitter explains the data although the cloud holds points
    /// that do: the question is whether any plausible position fits.
    pub(in crate::filter) fn best_fit(
        &self,
        mean: crate::model::propagation::Vec3,
        log_amp: Option<f64>,
    ) -> (crate::model::propagation::Vec3, Option<f64>) {
        let monitor = &self.state.monitor;
        let mut best = (mean, log_amp);
        let mut least = monitor.amplitude_misfit(&self.model, mean, log_amp);
        for (_, pos, la) in self.strided_particles(consistency::FIT_CANDIDATES) {
            let m = monitor.amplitude_misfit(&self.model, pos, la);
            if m < least {
                least = m;
                best = (pos, la);
            }
        }
        best
    }

    /// At most `at_most` evenly strided particles: index, position and
    /// log-amplitude (what the self-check reads of the cloud).
    pub(in crate::filter) fn strided_particles(
        &self,
        at_most: usize,
    ) -> impl Iterator<Item = (usize, crate::model::propagation::Vec3, Option<f64>)> + '_ {
        let p = &self.state.particles;
        let stride = p.len().div_ceil(at_most).max(1);
        (0..p.len())
            .step_by(stride)
            .map(move |i| (i, p.position(i), p.log_amp.as_ref().map(|l| l[i])))
    }

    /// Whether sample `s` holds the receiver's noise alone under the cloud's
    /// predictive ([`consistency::silence_test`], on at most
    /// [`consistency::SILENCE_PARTICLES`] evenly strided particles): its
    /// modulus when it does.
    pub(in crate::filter) fn silent(&self, s: &L::Prepared) -> Option<f64> {
        let (parts, logw) = self.predictive_parts(s);
        let m = parts.first()?.modulus_raw;
        consistency::silence_test(&parts, &logw).then_some(m)
    }

    /// Whether sample `s`'s modulus is an outlier under the cloud's
    /// predictive ([`consistency::outlier_test`], on the same particles
    /// as [`Self::silent`]).
    pub(in crate::filter) fn outlier(&self, s: &L::Prepared) -> bool {
        let (parts, logw) = self.predictive_parts(s);
        consistency::outlier_test(&parts, &logw)
    }

    /// Whether sample `s`'s modulus fits the cloud's predictive
    /// ([`consistency::fits`]).
    pub(in crate::filter) fn fits(&self, s: &L::Prepared) -> bool {
        let (parts, logw) = self.predictive_parts(s);
        consistency::fits(&parts, &logw)
    }

    /// Sample `s`'s amplitude parts at at most
    /// [`consistency::SILENCE_PARTICLES`] evenly strided particles, and
    /// their log-weights with the open tick's.
    fn predictive_parts(&self, s: &L::Prepared) -> (Vec<crate::model::measurement::AmplitudeParts>, Vec<f64>) {
        let p = &self.state.particles;
        let mut parts = Vec::with_capacity(consistency::SILENCE_PARTICLES);
        let mut logw = Vec::with_capacity(consistency::SILENCE_PARTICLES);
        for (i, pos, la) in self.strided_particles(consistency::SILENCE_PARTICLES) {
            if let Some(a) = self.model.amplitude_parts(s, pos, la) {
                parts.push(a);
                logw.push(p.logw[i] + self.state.pending.get(i).copied().unwrap_or(0.0));
            }
        }
        (parts, logw)
    }
}
