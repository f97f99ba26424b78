//! Particles as a struct of arrays: one `Vec<f64>` per state component, so
//! the per-particle loops stream through memory and vectorise.

use serde::{Deserialize, Serialize};

/// The particle cloud. Optional components are `None` when the model does
/// not carry them (a static emitter has no velocity): memory stays at the
/// few columns that are used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Particles {
    /// Emitter position, m: x, y, z columns.
    pub pos: [Vec<f64>; 3],
    /// Emitter velocity, m/s (constant-velocity motion only).
    pub vel: Option<[Vec<f64>; 3]>,
    /// ln |s| (when the emitter strength is estimated).
    pub log_amp: Option<Vec<f64>>,
    /// Log-weights, normalised (log-sum-exp = 0) after each tick.
    pub logw: Vec<f64>,
}

/// Mutable views of one chunk of the state columns (for the motion model).
pub struct StateChunk<'a> {
    pub pos: [&'a mut [f64]; 3],
    pub vel: Option<[&'a mut [f64]; 3]>,
}

/// The position and velocity columns cut into chunks of `size` particles
/// ([`Particles::state_chunks`], for callers that also borrow other fields).
pub fn split_state<'a>(
    pos: &'a mut [Vec<f64>; 3],
    vel: &'a mut Option<[Vec<f64>; 3]>,
    size: usize,
) -> Vec<StateChunk<'a>> {
    let [x, y, z] = pos;
    let (mut xs, mut ys, mut zs) = (x.chunks_mut(size), y.chunks_mut(size), z.chunks_mut(size));
    let mut vs = vel
        .as_mut()
        .map(|[a, b, c]| (a.chunks_mut(size), b.chunks_mut(size), c.chunks_mut(size)));
    let mut out = Vec::new();
    while let (Some(a), Some(b), Some(c)) = (xs.next(), ys.next(), zs.next()) {
        let vel = vs
            .as_mut()
            .and_then(|(va, vb, vc)| Some([va.next()?, vb.next()?, vc.next()?]));
        out.push(StateChunk { pos: [a, b, c], vel });
    }
    out
}

impl Particles {
    /// The state columns cut into chunks of `size` particles (the last may
    /// be shorter), so chunks can be moved in parallel.
    pub fn state_chunks(&mut self, size: usize) -> Vec<StateChunk<'_>> {
        split_state(&mut self.pos, &mut self.vel, size)
    }

    pub fn len(&self) -> usize {
        self.logw.len()
    }

    pub fn is_empty(&self) -> bool {
        self.logw.is_empty()
    }

    /// Every state column, in a fixed order: x, y, z, [vx, vy, vz], [ln|s|].
    pub fn columns(&self) -> Vec<&Vec<f64>> {
        let mut c: Vec<&Vec<f64>> = self.pos.iter().collect();
        if let Some(v) = &self.vel {
            c.extend(v.iter());
        }
        if let Some(a) = &self.log_amp {
            c.push(a);
        }
        c
    }

    pub fn columns_mut(&mut self) -> Vec<&mut Vec<f64>> {
        let mut c: Vec<&mut Vec<f64>> = self.pos.iter_mut().collect();
        if let Some(v) = &mut self.vel {
            c.extend(v.iter_mut());
        }
        if let Some(a) = &mut self.log_amp {
            c.push(a);
        }
        c
    }

    /// State dimension (number of columns).
    pub fn dim(&self) -> usize {
        3 + if self.vel.is_some() { 3 } else { 0 } + usize::from(self.log_amp.is_some())
    }

    /// The position of particle i, m.
    pub fn position(&self, i: usize) -> [f64; 3] {
        [self.pos[0][i], self.pos[1][i], self.pos[2][i]]
    }

    /// The state of particle i as a vector in column order.
    pub fn state(&self, i: usize) -> Vec<f64> {
        self.columns().iter().map(|c| c[i]).collect()
    }

    /// Replace every column by its values at `ancestors` and reset the
    /// weights to uniform. `scratch` is reused between calls (one column of
    /// extra memory, not a second cloud).
    ///
    /// Columns flagged in `uniform` (same value in every particle, such as
    /// a z that neither the prior nor the motion spreads) are left as they
    /// are: gathering them would copy the value onto itself.
    pub fn gather(&mut self, ancestors: &[u32], scratch: &mut Vec<f64>, uniform: &[bool]) {
        use rayon::prelude::*;
        let par = ancestors.len() >= crate::filter::PAR_MIN;
        for (c, col) in self.columns_mut().into_iter().enumerate() {
            // the swap below leaves the previous column in `scratch`: its
            // length is the old cloud's when the cloud is resized
            scratch.resize(ancestors.len(), 0.0);
            if uniform.get(c).copied().unwrap_or(false) {
                debug_assert!(
                    col.iter().all(|v| v.to_bits() == col[0].to_bits()),
                    "column {c} is not uniform"
                );
                continue;
            }
            let src: &[f64] = col;
            let fill = |(s, a): (&mut [f64], &[u32])| {
                for (x, &i) in s.iter_mut().zip(a) {
                    *x = src[i as usize];
                }
            };
            if par {
                scratch
                    .par_chunks_mut(crate::filter::CHUNK)
                    .zip(ancestors.par_chunks(crate::filter::CHUNK))
                    .for_each(fill);
            } else {
                scratch
                    .chunks_mut(crate::filter::CHUNK)
                    .zip(ancestors.chunks(crate::filter::CHUNK))
                    .for_each(fill);
            }
            std::mem::swap(col, scratch);
        }
        let uniform = -(ancestors.len() as f64).ln();
        fill_column(&mut self.logw, ancestors.len(), uniform);
    }
}

/// Set `col` to `n` copies of `value`: in place and chunk-parallel on a
/// large cloud (a single-threaded fill of a 1e6 column is a millisecond of
/// a step that is otherwise spread over every core).
pub fn fill_column(col: &mut Vec<f64>, n: usize, value: f64) {
    use rayon::prelude::*;
    col.resize(n, value);
    if n >= crate::filter::PAR_MIN {
        col.par_chunks_mut(crate::filter::CHUNK).for_each(|c| c.fill(value));
    } else {
        col.fill(value);
    }
}
