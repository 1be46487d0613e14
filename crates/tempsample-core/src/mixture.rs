//! Task mixtures: how likely each task is at a given training progress.

use crate::alias::compensated_sum;
use crate::error::{validate_weights, Result, SampleError};
use crate::schedule::Schedule;

/// Most tasks a mixture may hold (alias tables index with u32).
pub const MAX_TASKS: usize = crate::alias::MAX_OUTCOMES;

#[derive(Clone, Debug, PartialEq)]
pub enum MixtureKind {
    /// Fixed probabilities (proportional, uniform, explicit weights, UniMax, ReMix).
    Static { weights: Vec<f64> },
    /// p_i ∝ exp(log_mass_i / tau(t)), with log_mass_i = log(w_i n_i).
    Temperature {
        log_mass: Vec<f64>,
        schedule: Schedule,
    },
}

/// A named policy and its parameters (kept for fingerprints and reports).
#[derive(Clone, Debug, PartialEq)]
pub struct Mixture {
    policy: &'static str,
    kind: MixtureKind,
}

fn validate_sizes(sizes: &[f64]) -> Result<()> {
    validate_weights("sizes", sizes, MAX_TASKS)
}

impl Mixture {
    /// p_i ∝ (w_i n_i)^(1/tau(t)); `base_weights` default to 1.
    pub fn temperature(
        sizes: &[f64],
        schedule: Schedule,
        base_weights: Option<&[f64]>,
    ) -> Result<Self> {
        validate_sizes(sizes)?;
        if let Some(w) = base_weights {
            if w.len() != sizes.len() {
                return Err(SampleError::InvalidArgument(format!(
                    "base_weights has {} entries but sizes has {}; give one weight per task",
                    w.len(),
                    sizes.len()
                )));
            }
            validate_weights("base_weights", w, MAX_TASKS)?;
        }
        // Log space: n up to 1e12 and tau up to 1e6 neither overflow nor underflow.
        let log_mass: Vec<f64> = sizes
            .iter()
            .enumerate()
            .map(|(i, &n)| {
                let w = base_weights.map_or(1.0, |w| w[i]);
                if n > 0.0 && w > 0.0 {
                    n.ln() + w.ln()
                } else {
                    f64::NEG_INFINITY
                }
            })
            .collect();
        if log_mass.iter().all(|l| *l == f64::NEG_INFINITY) {
            return Err(SampleError::ZeroSum {
                field: "sizes * base_weights".into(),
                len: sizes.len(),
            });
        }
        Ok(Self {
            policy: "temperature",
            kind: MixtureKind::Temperature { log_mass, schedule },
        })
    }

    /// Proportional to size: temperature 1, computed without the log round trip.
    pub fn proportional(sizes: &[f64]) -> Result<Self> {
        validate_sizes(sizes)?;
        Ok(Self {
            policy: "proportional",
            kind: MixtureKind::Static {
                weights: sizes.to_vec(),
            },
        })
    }

    /// Equal probability for every task with data (size > 0).
    pub fn uniform(sizes: &[f64]) -> Result<Self> {
        validate_sizes(sizes)?;
        Ok(Self {
            policy: "uniform",
            kind: MixtureKind::Static {
                weights: sizes
                    .iter()
                    .map(|&n| if n > 0.0 { 1.0 } else { 0.0 })
                    .collect(),
            },
        })
    }

    /// Explicit task weights (e.g. from ReMix or a hand-made mixture table).
    pub fn weights(weights: &[f64]) -> Result<Self> {
        validate_weights("weights", weights, MAX_TASKS)?;
        Ok(Self {
            policy: "weights",
            kind: MixtureKind::Static {
                weights: weights.to_vec(),
            },
        })
    }

    /// UniMax (Chung et al., 2023): spread `budget` samples as uniformly as possible over tasks,
    /// visiting them from the smallest, with at most `max_epochs` passes over any task.
    pub fn unimax(sizes: &[f64], budget: f64, max_epochs: f64) -> Result<Self> {
        validate_sizes(sizes)?;
        if !(budget.is_finite() && budget > 0.0) {
            return Err(SampleError::InvalidArgument(format!(
                "UniMax budget = {budget}; expected a finite number of samples > 0"
            )));
        }
        if !(max_epochs.is_finite() && max_epochs > 0.0) {
            return Err(SampleError::InvalidArgument(format!(
                "UniMax max_epochs = {max_epochs}; expected a finite number > 0"
            )));
        }
        let mut order: Vec<usize> = (0..sizes.len()).filter(|&i| sizes[i] > 0.0).collect();
        order.sort_by(|&a, &b| sizes[a].total_cmp(&sizes[b]).then(a.cmp(&b)));
        let mut allocation = vec![0.0; sizes.len()];
        let mut remaining = budget;
        for (k, &i) in order.iter().enumerate() {
            let tasks_left = (order.len() - k) as f64;
            let give = (remaining / tasks_left).min(max_epochs * sizes[i]);
            allocation[i] = give;
            remaining -= give;
        }
        // Relative slack: float division leaves crumbs.
        if remaining > budget * 1e-9 {
            let capacity = max_epochs * compensated_sum(sizes);
            return Err(SampleError::InvalidMixture(format!(
                "UniMax cannot place a budget of {budget} samples: max_epochs = {max_epochs} \
                 allows at most {capacity} (max_epochs x total size); raise max_epochs or lower \
                 the budget"
            )));
        }
        Ok(Self {
            policy: "unimax",
            kind: MixtureKind::Static {
                weights: allocation,
            },
        })
    }

    pub fn policy(&self) -> &'static str {
        self.policy
    }

    pub fn kind(&self) -> &MixtureKind {
        &self.kind
    }

    pub fn num_tasks(&self) -> usize {
        match &self.kind {
            MixtureKind::Static { weights } => weights.len(),
            MixtureKind::Temperature { log_mass, .. } => log_mass.len(),
        }
    }

    pub fn schedule(&self) -> Option<Schedule> {
        match &self.kind {
            MixtureKind::Static { .. } => None,
            MixtureKind::Temperature { schedule, .. } => Some(*schedule),
        }
    }

    /// Whether the probabilities change with progress.
    pub fn is_static(&self) -> bool {
        self.schedule().is_none_or(|s| s.is_constant())
    }

    /// Unnormalised weights at `progress` (the alias table normalises exactly).
    pub fn weights_at(&self, progress: f64) -> Result<Vec<f64>> {
        match &self.kind {
            MixtureKind::Static { weights } => Ok(weights.clone()),
            MixtureKind::Temperature { log_mass, schedule } => {
                let tau = schedule.temperature(progress)?;
                let top = log_mass.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                Ok(log_mass
                    .iter()
                    .map(|&l| {
                        if l == f64::NEG_INFINITY {
                            0.0
                        } else {
                            ((l - top) / tau).exp()
                        }
                    })
                    .collect())
            }
        }
    }

    /// Normalised probabilities at `progress`.
    pub fn probabilities(&self, progress: f64) -> Result<Vec<f64>> {
        let w = self.weights_at(progress)?;
        let total = compensated_sum(&w);
        Ok(w.iter().map(|&x| x / total).collect())
    }

    /// A stable text description of the policy and its parameters (for fingerprints).
    pub fn describe(&self) -> String {
        match &self.kind {
            MixtureKind::Static { weights } => format!("{}:{:?}", self.policy, weights),
            MixtureKind::Temperature { log_mass, schedule } => {
                format!("{}:{}:{:?}", self.policy, schedule, log_mass)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schedule::ScheduleKind;

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter()
            .zip(b)
            .all(|(x, y)| (x - y).abs() <= tol * y.abs().max(1e-300))
    }

    #[test]
    fn temperature_matches_formula() {
        let sizes = [3000.0, 50.0, 50.0, 7.0];
        for tau in [0.5, 1.0, 2.0, 5.0] {
            let m = Mixture::temperature(&sizes, Schedule::constant(tau).unwrap(), None).unwrap();
            let raw: Vec<f64> = sizes.iter().map(|n: &f64| n.powf(1.0 / tau)).collect();
            let z: f64 = raw.iter().sum();
            let expect: Vec<f64> = raw.iter().map(|r| r / z).collect();
            assert!(close(&m.probabilities(0.3).unwrap(), &expect, 1e-12));
        }
    }

    #[test]
    fn extreme_sizes_and_temperatures() {
        let sizes = [1e12, 1.0, 0.0];
        let m = Mixture::temperature(&sizes, Schedule::constant(1e6).unwrap(), None).unwrap();
        let p = m.probabilities(0.0).unwrap();
        assert!(p.iter().all(|x| x.is_finite()));
        assert_eq!(p[2], 0.0);
        assert!((p[0] - 0.5).abs() < 1e-4 && (p[1] - 0.5).abs() < 1e-4);
        let cold = Mixture::temperature(&sizes, Schedule::constant(1e-3).unwrap(), None).unwrap();
        let p = cold.probabilities(0.0).unwrap();
        assert_eq!(p[0], 1.0);
        assert_eq!(p[1], 0.0);
    }

    #[test]
    fn base_weights_multiply_sizes() {
        let sizes = [100.0, 10.0];
        let m = Mixture::temperature(&sizes, Schedule::constant(2.0).unwrap(), Some(&[1.0, 10.0]))
            .unwrap();
        let p = m.probabilities(0.0).unwrap();
        assert!((p[0] - 0.5).abs() < 1e-12);
        assert!(
            Mixture::temperature(&sizes, Schedule::constant(2.0).unwrap(), Some(&[1.0])).is_err()
        );
    }

    #[test]
    fn schedule_progress_moves_probabilities() {
        let sizes = [1000.0, 10.0];
        let s = Schedule::new(ScheduleKind::Cosine, 1.0, 5.0).unwrap();
        let m = Mixture::temperature(&sizes, s, None).unwrap();
        let p0 = m.probabilities(0.0).unwrap();
        let p1 = m.probabilities(1.0).unwrap();
        assert!((p0[1] - 10.0 / 1010.0).abs() < 1e-12);
        let r = 10f64.powf(0.2) / (1000f64.powf(0.2) + 10f64.powf(0.2));
        assert!((p1[1] - r).abs() < 1e-12);
        assert!(!m.is_static());
    }

    #[test]
    fn uniform_and_unimax() {
        let u = Mixture::uniform(&[5.0, 0.0, 1.0]).unwrap();
        assert_eq!(u.probabilities(0.0).unwrap(), vec![0.5, 0.0, 0.5]);
        // Budget 300 over sizes [10, 100, 1000] with 2 epochs: 20 (cap), 140, 140.
        let m = Mixture::unimax(&[10.0, 100.0, 1000.0], 300.0, 2.0).unwrap();
        let p = m.probabilities(0.0).unwrap();
        assert!(close(
            &p,
            &[20.0 / 300.0, 140.0 / 300.0, 140.0 / 300.0],
            1e-12
        ));
        assert!(matches!(
            Mixture::unimax(&[10.0, 10.0], 100.0, 2.0),
            Err(SampleError::InvalidMixture(_))
        ));
    }

    #[test]
    fn invalid_inputs() {
        let c = Schedule::constant(1.0).unwrap();
        assert!(Mixture::temperature(&[], c, None).is_err());
        assert!(Mixture::temperature(&[1.0, f64::NAN], c, None).is_err());
        assert!(Mixture::temperature(&[1.0, -1.0], c, None).is_err());
        assert!(Mixture::temperature(&[0.0, 0.0], c, None).is_err());
        assert!(Mixture::weights(&[0.0]).is_err());
        assert!(Mixture::unimax(&[1.0], f64::NAN, 1.0).is_err());
    }
}
