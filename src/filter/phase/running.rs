//! The stage density kept per particle from tick to tick (issue 22): each
//! particle's running sums of every segment ([`Row`]: the last two
//! unwrapped residuals and sum e, sum t e, sum e^2) after the links it has
//! seen, so that a tick costs each particle its new samples, not its whole
//! history.
//!
//! [`Running::add_log_likelihood`] returns exactly what
//! [`super::add_log_likelihood`] returns, bit for bit: a row continues the
//! very sums that function accumulates (same terms, same order), and a
//! row is reused only where it is what that function would have reached
//! there, which is checked, not assumed:
//!
//! - the particle stands where the row was computed (its three coordinates
//!   equal, bit for bit: a resampled or moved particle starts over; rows
//!   follow the resampling through [`Running::gather`]);
//! - the segment is the one the row covered (same chain, same first time,
//!   a hash of the covered links' times equal), extended by later links;
//! - the degree is the row's.
//!
//! Everything else (a window that dropped the oldest samples, a slip that
//! cut a chain, a sample of the open tick older than a completed one, a
//! moving state) starts the particle's segment from its first link, which
//! is the plain function's cost and nothing worse. The rows are a cache,
//! not state: a filter restored from a checkpoint rebuilds them at its
//! first tick, with the same numbers.

use std::collections::HashMap;

use super::{extrapolate, rss, stage_term, wrap, Plan, Sums};
use crate::model::measurement::MeasurementModel;

/// One particle's running state in one segment: the last two unwrapped
/// residuals (for the extrapolation) and the sums of e, t e and e^2.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Row {
    e1: f64,
    e2: f64,
    se: f64,
    ste: f64,
    see: f64,
}

/// Which links of a segment the rows cover.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Covered {
    chain: u64,
    t0_bits: u64,
    links: usize,
    times: u64,
}

/// The rows of every particle over the segments of one plan, and the
/// positions they were computed at.
#[derive(Debug, Clone, Default)]
pub struct Running {
    degree: usize,
    segments: Vec<Covered>,
    /// `rows[i * segments.len() + s]`: particle i in segment s.
    rows: Vec<Row>,
    pos: [Vec<f64>; 3],
    /// (particle, segment) rows the call that made these continued.
    continued: usize,
}

/// One chunk of a [`Running`]'s particles, to be written by the MCMC
/// sweep that moves them ([`Running::chunks_mut`]).
#[derive(Debug)]
pub struct RowsChunk<'a> {
    degree: usize,
    segments: &'a [Covered],
    rows: &'a mut [Row],
    pos: [&'a mut [f64]; 3],
}

impl RowsChunk<'_> {
    /// Particle `j` of the chunk moved to `g`, where `from` (rows over the
    /// same plan, as [`Running::add_log_likelihood`] returned them for the
    /// proposals) holds its rows as particle `i`. Rows over another plan or
    /// degree are not taken: the particle then starts over at the next
    /// tick, as it would without them.
    pub fn take(&mut self, j: usize, from: &Running, i: usize, g: [f64; 3]) {
        if from.degree != self.degree || from.segments != self.segments {
            return;
        }
        let s = self.segments.len();
        self.rows[j * s..(j + 1) * s].copy_from_slice(&from.rows[i * s..(i + 1) * s]);
        for (col, v) in self.pos.iter_mut().zip(g) {
            col[j] = v;
        }
    }
}

/// A hash of the first `links` link times of a segment (FNV-1a over their
/// bits): what tells a segment that only grew from one that changed inside.
fn times_hash(times: impl Iterator<Item = f64>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for t in times {
        for b in t.to_bits().to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// What every particle shares in one segment of the new plan.
struct Shared {
    /// Times from the segment's first link.
    t: Vec<f64>,
    /// The completed ticks' links come first: how many.
    n_past: usize,
    kp: Sums,
    ka: Sums,
    /// The previous rows' segment and how many links they cover.
    from: Option<(usize, usize)>,
}

impl Running {
    /// The particles the rows follow.
    pub fn len(&self) -> usize {
        self.pos[0].len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// How many (particle, segment) rows the call that returned these
    /// continued from the previous ones instead of starting over.
    pub fn continued(&self) -> usize {
        self.continued
    }

    /// The rows and positions in chunks of `size` particles, for the
    /// sweeps that move them.
    pub fn chunks_mut(&mut self, size: usize) -> Vec<RowsChunk<'_>> {
        let s = self.segments.len();
        let (degree, segments) = (self.degree, &self.segments[..]);
        let [x, y, z] = &mut self.pos;
        let rows: Vec<&mut [Row]> = if s == 0 {
            (0..x.len().div_ceil(size)).map(|_| <&mut [Row]>::default()).collect()
        } else {
            self.rows.chunks_mut(size * s).collect()
        };
        rows.into_iter()
            .zip(x.chunks_mut(size).zip(y.chunks_mut(size)).zip(z.chunks_mut(size)))
            .map(|(rows, ((x, y), z))| RowsChunk {
                degree,
                segments,
                rows,
                pos: [x, y, z],
            })
            .collect()
    }

    /// Follow a resampling: particle i of the new cloud is particle
    /// `ancestors[i]` of the old.
    pub fn gather(&mut self, ancestors: &[u32]) {
        let s = self.segments.len();
        let rows = ancestors
            .iter()
            .flat_map(|&a| {
                let a = a as usize;
                self.rows[a * s..(a + 1) * s].iter().copied()
            })
            .collect();
        self.rows = rows;
        for col in &mut self.pos {
            *col = ancestors.iter().map(|&a| col[a as usize]).collect();
        }
    }

    /// [`super::add_log_likelihood`] of a still emitter at `pos` (every
    /// particle of the cloud), continuing the rows of `prev` where they
    /// apply (module docs). Returns the rows after every link of `plan`,
    /// which are the next tick's completed ones; `None` (and the plain
    /// function's numbers) when a segment holds an open tick's link before
    /// a completed one.
    #[allow(clippy::too_many_arguments)]
    pub fn add_log_likelihood<L: MeasurementModel>(
        prev: Option<&Running>,
        model: &L,
        plan: &Plan<L::Prepared>,
        degree: usize,
        noise: super::PhaseNoise,
        pos: [&[f64]; 3],
        past: &mut [f64],
        all: &mut [f64],
    ) -> Option<Running>
    where
        L::Prepared: Sync,
    {
        if !noise.wander.is_none() {
            // the wander's Kalman states are not kept from tick to tick yet
            super::add_log_likelihood(model, plan, degree, noise, pos, None, past, all);
            return None;
        }
        let super::PhaseNoise {
            sigma_turns, noise_dof, ..
        } = noise;
        let n = past.len();
        let prev = prev.filter(|p| p.degree == degree);
        let index: HashMap<(u64, u64), usize> = prev
            .map(|p| {
                p.segments
                    .iter()
                    .enumerate()
                    .map(|(k, c)| ((c.chain, c.t0_bits), k))
                    .collect()
            })
            .unwrap_or_default();
        let mut shared = Vec::with_capacity(plan.segments.len());
        let mut covered = Vec::with_capacity(plan.segments.len());
        for seg in &plan.segments {
            let n_past = seg.iter().take_while(|l| !l.pending).count();
            if seg[n_past..].iter().any(|l| !l.pending) {
                super::add_log_likelihood(model, plan, degree, noise, pos, None, past, all);
                return None;
            }
            let t0 = seg[0].t_s;
            let chain = model.phase_chain(&seg[0].sample).unwrap_or(u64::MAX);
            let t: Vec<f64> = seg.iter().map(|l| l.t_s - t0).collect();
            let (mut kp, mut ka) = (Sums::default(), Sums::default());
            for (j, &tj) in t.iter().enumerate() {
                ka.n += 1.0;
                ka.st += tj;
                ka.stt += tj * tj;
                if j < n_past {
                    kp.n += 1.0;
                    kp.st += tj;
                    kp.stt += tj * tj;
                }
            }
            let from = prev.and_then(|p| {
                let k = *index.get(&(chain, t0.to_bits()))?;
                let c = p.segments[k];
                (c.links <= n_past && c.times == times_hash(seg[..c.links].iter().map(|l| l.t_s)))
                    .then_some((k, c.links))
            });
            shared.push(Shared {
                t,
                n_past,
                kp,
                ka,
                from,
            });
            covered.push(Covered {
                chain,
                t0_bits: t0.to_bits(),
                links: seg.len(),
                times: times_hash(seg.iter().map(|l| l.t_s)),
            });
        }
        let s_new = plan.segments.len();
        let mut rows = vec![Row::default(); n * s_new];
        let dof = (degree + 1) as f64;
        let term = stage_term(sigma_turns, noise_dof);
        let continued = std::sync::atomic::AtomicUsize::new(0);
        let run = |(c, ((past, all), rows)): ChunkOf<'_>| {
            let base = c * CHUNK;
            let mut went_on = 0;
            for (k, (pv, av)) in past.iter_mut().zip(all.iter_mut()).enumerate() {
                let i = base + k;
                let g = [pos[0][i], pos[1][i], pos[2][i]];
                let reuse =
                    prev.filter(|p| p.len() == n && p.pos[0][i] == g[0] && p.pos[1][i] == g[1] && p.pos[2][i] == g[2]);
                for (s, (seg, sh)) in plan.segments.iter().zip(&shared).enumerate() {
                    let (mut row, start) = match (reuse, sh.from) {
                        (Some(p), Some((ps, links))) => {
                            went_on += 1;
                            (p.rows[i * p.segments.len() + ps], links)
                        }
                        _ => (Row::default(), 0),
                    };
                    let mut at_past = row;
                    for j in start..seg.len() {
                        if j == sh.n_past {
                            at_past = row;
                        }
                        let r = model.phase_residual_turns(&seg[j].sample, g);
                        let tj = sh.t[j];
                        let e = if j == 0 {
                            r
                        } else {
                            let (t1, t2) = (sh.t[j - 1], if j >= 2 { sh.t[j - 2] } else { 0.0 });
                            let x = extrapolate(degree, j, row.e1, row.e2, tj, t1, t2);
                            x + wrap(r - x)
                        };
                        row.e2 = row.e1;
                        row.e1 = e;
                        row.se += e;
                        row.ste += tj * e;
                        row.see += e * e;
                    }
                    if sh.n_past == seg.len() {
                        at_past = row;
                    }
                    if sh.ka.n > dof {
                        *av += term(rss(degree, &sh.ka, row.se, row.ste, row.see), sh.ka.n - dof);
                    }
                    if sh.kp.n > dof {
                        *pv += term(rss(degree, &sh.kp, at_past.se, at_past.ste, at_past.see), sh.kp.n - dof);
                    }
                    rows[k * s_new + s] = row;
                }
            }
            continued.fetch_add(went_on, std::sync::atomic::Ordering::Relaxed);
        };
        let width = CHUNK * s_new.max(1);
        if n >= crate::filter::PAR_MIN {
            use rayon::prelude::*;
            past.par_chunks_mut(CHUNK)
                .zip(all.par_chunks_mut(CHUNK))
                .zip(rows.par_chunks_mut(width))
                .enumerate()
                .for_each(run);
        } else {
            past.chunks_mut(CHUNK)
                .zip(all.chunks_mut(CHUNK))
                .zip(rows.chunks_mut(width))
                .enumerate()
                .for_each(run);
        }
        Some(Running {
            degree,
            segments: covered,
            rows,
            pos: [pos[0].to_vec(), pos[1].to_vec(), pos[2].to_vec()],
            continued: continued.into_inner(),
        })
    }
}

/// One chunk of the pass: its index, its particles' (past, all) and rows.
type ChunkOf<'a> = (usize, ((&'a mut [f64], &'a mut [f64]), &'a mut [Row]));

/// Particles per chunk of the parallel pass (the filter's).
const CHUNK: usize = crate::filter::CHUNK;

#[cfg(test)]
mod tests {
    use super::super::{add_log_likelihood, Break, PhaseNoise, Plan};
    use super::*;
    use crate::model::measurement::{EmitterModel, Observation};
    use crate::model::scenario::Scenario;

    fn obs(s: &Scenario, i: usize, t: f64) -> Observation {
        let truth = s.truth();
        let (rx, r) = truth.received(i, t);
        // a little phase noise, so that the sums are not those of a line
        let z = r.complex() * num_complex::Complex64::from_polar(1.0, 0.2 * (7.3 * t + i as f64).sin());
        Observation {
            receiver: s.receivers[i].id.clone(),
            seq: t as u64,
            t_s: t,
            rx,
            value: z,
            noise_sigma: None,
        }
    }

    /// Tick after tick, through a resampling, moved particles, a slip, a
    /// window that drops the oldest samples and a late sample, the running
    /// sums give the plain function's numbers bit for bit, under both
    /// degrees and both noise forms; and they do continue where they may
    /// (the test would pass with a cache that never hits, so the hits are
    /// counted).
    #[test]
    fn running_sums_equal_the_whole_chains_bit_for_bit() {
        let s = Scenario::paper();
        let model = EmitterModel::from_scenario(&s);
        let g = s.emitter.position_m;
        let n = 301;
        let mut pos: [Vec<f64>; 3] = [
            (0..n).map(|i| g[0] + 3.0 * (1.7 * i as f64).sin()).collect(),
            (0..n).map(|i| g[1] + 3.0 * (2.3 * i as f64).cos()).collect(),
            vec![g[2]; n],
        ];
        let chain2 = model.phase_chain(&model.prepare(&obs(&s, 2, 1.0))).unwrap();
        for degree in [0, 1] {
            for dof in [10.0, f64::INFINITY] {
                let mut prev: Option<Running> = None;
                let mut hits = 0;
                for k in 1..=30u32 {
                    let first = if k >= 20 { 3 } else { 1 };
                    let mut samples = Vec::new();
                    for t in first..=k {
                        for i in 0..s.receivers.len() {
                            let pending = t == k || (k == 25 && t == 23 && i == 1);
                            samples.push((model.prepare(&obs(&s, i, f64::from(t))), pending));
                        }
                    }
                    let breaks = if k >= 12 {
                        vec![Break {
                            chain: chain2,
                            t_s: 12.0,
                        }]
                    } else {
                        vec![]
                    };
                    let plan = Plan::new(&model, samples.into_iter(), 1.5, &breaks);
                    if k == 8 {
                        let anc: Vec<u32> = (0..n as u32).map(|i| (i / 3) * 2).collect();
                        for col in &mut pos {
                            *col = anc.iter().map(|&a| col[a as usize]).collect();
                        }
                        if let Some(p) = &mut prev {
                            p.gather(&anc);
                        }
                    }
                    if k == 15 {
                        for x in pos[0].iter_mut().step_by(3) {
                            *x += 0.1;
                        }
                    }
                    let cols = [&pos[0][..], &pos[1][..], &pos[2][..]];
                    let (mut p0, mut a0) = (vec![0.0; n], vec![0.0; n]);
                    let noise = PhaseNoise {
                        noise_dof: dof,
                        ..PhaseNoise::known(0.01)
                    };
                    add_log_likelihood(&model, &plan, degree, noise, cols, None, &mut p0, &mut a0);
                    let (mut p1, mut a1) = (vec![0.0; n], vec![0.0; n]);
                    let next = Running::add_log_likelihood(
                        prev.as_ref(),
                        &model,
                        &plan,
                        degree,
                        noise,
                        cols,
                        &mut p1,
                        &mut a1,
                    );
                    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&p0), bits(&p1), "past, degree {degree}, dof {dof}, tick {k}");
                    assert_eq!(bits(&a0), bits(&a1), "all, degree {degree}, dof {dof}, tick {k}");
                    assert!(a0.iter().all(|v| v.is_finite() && *v != 0.0) || k < 3, "tick {k}");
                    // a late sample (tick 25): the plain function's numbers, no rows
                    assert_eq!(next.is_none(), k == 25, "tick {k}");
                    let went_on = next.as_ref().map_or(0, Running::continued);
                    match k {
                        // every particle and segment continues
                        2..=7 | 9..=11 | 13 | 14 | 16..=19 | 21..=24 | 27..=30 => {
                            assert_eq!(went_on, n * plan.segments.len(), "tick {k}")
                        }
                        // none: the first tick, after the late sample
                        1 | 25 | 26 => assert_eq!(went_on, 0, "tick {k}"),
                        // the window moved every first time but that of
                        // the slip's second segment
                        20 => assert_eq!(went_on, n),
                        // the resampled cloud continues; the slip's receiver
                        // starts over in its new segment; a third of the
                        // particles moved
                        8 => assert_eq!(went_on, n * plan.segments.len()),
                        12 => assert_eq!(went_on, n * (plan.segments.len() - 1)),
                        15 => assert_eq!(went_on, (n - n.div_ceil(3)) * plan.segments.len()),
                        _ => unreachable!(),
                    }
                    hits += went_on;
                    prev = next;
                }
                assert!(hits > 0);
            }
        }
    }
}
