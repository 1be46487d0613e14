//! Temperature schedules tau(t) over training progress t in [0, 1].

use crate::error::{Result, SampleError};
use std::f64::consts::PI;
use std::fmt;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ScheduleKind {
    Constant,
    Linear,
    /// `a + (b - a)(1 - cos(pi t)) / 2`, the seed paper's schedule.
    Cosine,
    /// Geometric interpolation `a (b / a)^t`.
    Exponential,
}

impl ScheduleKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Constant => "constant",
            Self::Linear => "linear",
            Self::Cosine => "cosine",
            Self::Exponential => "exponential",
        }
    }

    pub fn parse(name: &str) -> Result<Self> {
        Ok(match name.trim().to_ascii_lowercase().as_str() {
            "constant" | "const" | "fixed" => Self::Constant,
            "linear" | "lin" => Self::Linear,
            "cosine" | "cos" => Self::Cosine,
            "exponential" | "exp" | "geometric" => Self::Exponential,
            other => {
                return Err(SampleError::InvalidSchedule(format!(
                "unknown schedule kind {other:?}; expected constant, linear, cosine or exponential"
            )))
            }
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Schedule {
    kind: ScheduleKind,
    start: f64,
    end: f64,
}

fn check_tau(field: &str, value: f64) -> Result<f64> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(SampleError::InvalidTemperature {
            field: field.into(),
            value,
        })
    }
}

impl Schedule {
    pub fn new(kind: ScheduleKind, start: f64, end: f64) -> Result<Self> {
        let start = check_tau("start temperature", start)?;
        let end = check_tau("end temperature", end)?;
        if kind == ScheduleKind::Constant && start != end {
            return Err(SampleError::InvalidSchedule(format!(
                "a constant schedule has one temperature, got start {start} and end {end}"
            )));
        }
        Ok(Self { kind, start, end })
    }

    pub fn constant(tau: f64) -> Result<Self> {
        check_tau("temperature", tau)?;
        Self::new(ScheduleKind::Constant, tau, tau)
    }

    /// Parses `cosine:1:5`, `linear:5:1`, `exponential:1:5`, `constant:5` or a bare number.
    pub fn parse(spec: &str) -> Result<Self> {
        let parts: Vec<&str> = spec.split(':').map(str::trim).collect();
        let number = |s: &str| -> Result<f64> {
            s.parse::<f64>().map_err(|_| {
                SampleError::InvalidSchedule(format!("{s:?} in schedule {spec:?} is not a number"))
            })
        };
        match parts.as_slice() {
            [tau] if tau.parse::<f64>().is_ok() => Self::constant(number(tau)?),
            [kind, tau] => {
                let kind = ScheduleKind::parse(kind)?;
                if kind != ScheduleKind::Constant {
                    return Err(SampleError::InvalidSchedule(format!(
                        "schedule {spec:?}: {} needs a start and an end, e.g. {}:1:5",
                        kind.name(),
                        kind.name()
                    )));
                }
                Self::constant(number(tau)?)
            }
            [kind, a, b] => Self::new(ScheduleKind::parse(kind)?, number(a)?, number(b)?),
            _ => Err(SampleError::InvalidSchedule(format!(
                "cannot parse {spec:?}; expected KIND:START:END (e.g. cosine:1:5) or constant:TAU"
            ))),
        }
    }

    pub fn kind(&self) -> ScheduleKind {
        self.kind
    }

    pub fn start(&self) -> f64 {
        self.start
    }

    pub fn end(&self) -> f64 {
        self.end
    }

    pub fn is_constant(&self) -> bool {
        self.kind == ScheduleKind::Constant || self.start == self.end
    }

    /// tau at progress `t`, clamped to [0, 1]; NaN progress is an error.
    pub fn temperature(&self, progress: f64) -> Result<f64> {
        if progress.is_nan() {
            return Err(SampleError::InvalidArgument(
                "progress is NaN; expected a number in [0, 1]".into(),
            ));
        }
        let t = progress.clamp(0.0, 1.0);
        let (a, b) = (self.start, self.end);
        Ok(match self.kind {
            ScheduleKind::Constant => a,
            ScheduleKind::Linear => a + (b - a) * t,
            ScheduleKind::Cosine => a + (b - a) * (1.0 - (PI * t).cos()) / 2.0,
            ScheduleKind::Exponential => a * (b / a).powf(t),
        })
    }
}

impl fmt::Display for Schedule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.kind {
            ScheduleKind::Constant => write!(f, "constant:{}", self.start),
            kind => write!(f, "{}:{}:{}", kind.name(), self.start, self.end),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_and_midpoints() {
        for kind in [
            ScheduleKind::Linear,
            ScheduleKind::Cosine,
            ScheduleKind::Exponential,
        ] {
            for (a, b) in [(1.0, 5.0), (5.0, 1.0)] {
                let s = Schedule::new(kind, a, b).unwrap();
                assert!((s.temperature(0.0).unwrap() - a).abs() < 1e-12);
                assert!((s.temperature(1.0).unwrap() - b).abs() < 1e-12);
                assert_eq!(s.temperature(-3.0).unwrap(), s.temperature(0.0).unwrap());
                assert_eq!(s.temperature(7.0).unwrap(), s.temperature(1.0).unwrap());
            }
        }
        let cos = Schedule::new(ScheduleKind::Cosine, 1.0, 5.0).unwrap();
        assert!((cos.temperature(0.5).unwrap() - 3.0).abs() < 1e-12);
        let exp = Schedule::new(ScheduleKind::Exponential, 1.0, 4.0).unwrap();
        assert!((exp.temperature(0.5).unwrap() - 2.0).abs() < 1e-12);
        let lin = Schedule::new(ScheduleKind::Linear, 5.0, 1.0).unwrap();
        assert!((lin.temperature(0.25).unwrap() - 4.0).abs() < 1e-12);
    }

    #[test]
    fn invalid_temperatures() {
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                Schedule::constant(bad),
                Err(SampleError::InvalidTemperature { .. })
            ));
            assert!(Schedule::new(ScheduleKind::Cosine, 1.0, bad).is_err());
        }
        assert!(Schedule::constant(1.0)
            .unwrap()
            .temperature(f64::NAN)
            .is_err());
    }

    #[test]
    fn parse_round_trip() {
        for spec in ["cosine:1:5", "linear:5:1", "exponential:1:5", "constant:5"] {
            assert_eq!(Schedule::parse(spec).unwrap().to_string(), spec);
        }
        assert_eq!(
            Schedule::parse("2.5").unwrap(),
            Schedule::constant(2.5).unwrap()
        );
        assert!(Schedule::parse("cosine:1").is_err());
        assert!(Schedule::parse("wiggly:1:5").is_err());
        assert!(Schedule::parse("cosine:a:5").is_err());
        assert!(Schedule::parse("cosine:0:5").is_err());
    }
}
