//! Reference generators: allocation-free signals of time with their first two
//! derivatives (the feed-forward and the sliding manifold use them).
//!
//! The unit of a reference is the unit of the channel it drives: V in open loop,
//! m in position mode, N in force mode or as a prescribed external force.

use core::f64::consts::PI;

#[cfg(feature = "serde")]
use serde::Deserialize;

use crate::params::{limit, Limit, ParamError};

/// One sample of a reference: value and its first two time derivatives.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Setpoint {
    /// Value (V, m or N).
    pub value: f64,
    /// First derivative (per s).
    pub rate: f64,
    /// Second derivative (per s^2).
    pub accel: f64,
}

impl Setpoint {
    /// A constant setpoint.
    pub const fn constant(value: f64) -> Self {
        Self { value, rate: 0.0, accel: 0.0 }
    }
}

/// Anything that yields a setpoint at a time.
pub trait Signal {
    /// The setpoint at time `t_s`.
    fn sample(&self, t_s: f64) -> Setpoint;
}

/// The analytic reference generators.
///
/// `Copy` and stored in place: a [`Reference::Sequence`] makes the type about
/// 1 kB, the price of no allocation (it is copied when a scenario is built,
/// never in the loop).
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize), serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields))]
pub enum Reference {
    /// `value` for all time.
    Constant {
        /// The value.
        value: f64,
    },
    /// `initial` before `time_s`, `final` from then on.
    Step {
        /// Value before the step.
        initial: f64,
        /// Value after the step.
        #[cfg_attr(feature = "serde", serde(rename = "final"))]
        final_: f64,
        /// Time of the step in s.
        time_s: f64,
    },
    /// A periodic trapezoid: `low` for `delay_s`, a linear ramp to `high` over
    /// `rise_s`, `high` for `hold_s`, a ramp back over `fall_s`, `low` until the
    /// end of `period_s`.
    Trapezoid {
        /// Low level.
        low: f64,
        /// High level.
        high: f64,
        /// Time at `low` before the rise, in s.
        delay_s: f64,
        /// Rise time in s.
        rise_s: f64,
        /// Time at `high`, in s.
        hold_s: f64,
        /// Fall time in s.
        fall_s: f64,
        /// Period in s (at least the sum of the four phases).
        period_s: f64,
    },
    /// `offset + amplitude sin(2 pi frequency_hz t + phase_rad)`.
    Sine {
        /// Mean value.
        offset: f64,
        /// Amplitude.
        amplitude: f64,
        /// Frequency in Hz.
        frequency_hz: f64,
        /// Phase in rad (`-pi/2` turns the sine into `-cos`).
        #[cfg_attr(feature = "serde", serde(default))]
        phase_rad: f64,
    },
    /// A linear chirp from `start_hz` to `end_hz` over `duration_s`, then held at `end_hz`:
    /// `offset + amplitude sin(phi(t))`.
    Chirp {
        /// Mean value.
        offset: f64,
        /// Amplitude.
        amplitude: f64,
        /// Frequency at t = 0, in Hz.
        start_hz: f64,
        /// Frequency at `duration_s`, in Hz.
        end_hz: f64,
        /// Sweep time in s.
        duration_s: f64,
    },
    /// Segments one after the other, each in its own time (from 0 at its
    /// start) for its `duration_s`; after the last one, the value the last
    /// segment ends with (rate and acceleration zero). At most
    /// [`MAX_SEGMENTS`]; finding the segment costs at most that many
    /// comparisons.
    Sequence {
        /// The segments, in order.
        segments: Segments,
    },
}

/// Most segments a [`Reference::Sequence`] holds.
pub const MAX_SEGMENTS: usize = 24;

/// One segment of a [`Reference::Sequence`]: a signal of its own time `t`
/// (0 at the segment's start) for `duration_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize), serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields))]
pub enum Segment {
    /// `value` throughout.
    Constant {
        /// Length in s.
        duration_s: f64,
        /// The value.
        value: f64,
    },
    /// A straight line from `from` to `to` over the segment.
    Ramp {
        /// Length in s.
        duration_s: f64,
        /// Value at the start.
        from: f64,
        /// Value at the end.
        to: f64,
    },
    /// `offset + amplitude sin(2 pi frequency_hz t + phase_rad)`.
    Sine {
        /// Length in s.
        duration_s: f64,
        /// Mean value.
        offset: f64,
        /// Amplitude.
        amplitude: f64,
        /// Frequency in Hz.
        frequency_hz: f64,
        /// Phase in rad (`-pi/2`: `-cos`, which starts at `offset - amplitude`).
        #[cfg_attr(feature = "serde", serde(default))]
        phase_rad: f64,
    },
    /// A linear chirp from `start_hz` to `end_hz` over the segment:
    /// `offset + amplitude sin(phi(t))`, `phi(0) = 0`.
    Chirp {
        /// Length in s.
        duration_s: f64,
        /// Mean value.
        offset: f64,
        /// Amplitude.
        amplitude: f64,
        /// Frequency at the start, in Hz.
        start_hz: f64,
        /// Frequency at the end, in Hz.
        end_hz: f64,
    },
}

impl Segment {
    /// Length of the segment in s.
    pub fn duration_s(&self) -> f64 {
        match *self {
            Segment::Constant { duration_s, .. }
            | Segment::Ramp { duration_s, .. }
            | Segment::Sine { duration_s, .. }
            | Segment::Chirp { duration_s, .. } => duration_s,
        }
    }

    /// Checks the segment of a sequence read from table `field`, its levels
    /// against `level`; errors name `field.segments.KEY`.
    fn validate(&self, field: &'static str, level: Limit) -> Result<(), ParamError> {
        let f = |name| key(field, name);
        limit::SPAN_S.check(f("segments.duration_s"), self.duration_s())?;
        match *self {
            Segment::Constant { value, .. } => level.check(f("segments.value"), value),
            Segment::Ramp { from, to, .. } => {
                level.check(f("segments.from"), from)?;
                level.check(f("segments.to"), to)
            }
            Segment::Sine { offset, amplitude, frequency_hz, phase_rad, .. } => {
                level.check(f("segments.offset"), offset)?;
                level.check(f("segments.amplitude"), amplitude)?;
                limit::FREQUENCY_HZ.check(f("segments.frequency_hz"), frequency_hz)?;
                limit::PHASE_RAD.check(f("segments.phase_rad"), phase_rad)?;
                swing(f("segments.amplitude"), offset, amplitude, level)
            }
            Segment::Chirp { offset, amplitude, start_hz, end_hz, .. } => {
                level.check(f("segments.offset"), offset)?;
                level.check(f("segments.amplitude"), amplitude)?;
                limit::FREQUENCY_HZ.check(f("segments.start_hz"), start_hz)?;
                limit::FREQUENCY_HZ.check(f("segments.end_hz"), end_hz)?;
                swing(f("segments.amplitude"), offset, amplitude, level)
            }
        }
    }

    /// The setpoint at `t_s` from the segment's start (any `t_s`; the formula
    /// is not clamped to the segment).
    pub fn sample(&self, t_s: f64) -> Setpoint {
        match *self {
            Segment::Constant { value, .. } => Setpoint::constant(value),
            Segment::Ramp { duration_s, from, to } => {
                let rate = (to - from) / duration_s;
                Setpoint { value: from + rate * t_s, rate, accel: 0.0 }
            }
            Segment::Sine { offset, amplitude, frequency_hz, phase_rad, .. } => {
                sine(offset, amplitude, frequency_hz, phase_rad, t_s)
            }
            Segment::Chirp { duration_s, offset, amplitude, start_hz, end_hz } => {
                chirp(offset, amplitude, start_hz, end_hz, duration_s, t_s)
            }
        }
    }
}

/// The segments of a [`Reference::Sequence`]: 1 to [`MAX_SEGMENTS`], stored
/// in place (no allocation; `Copy`).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize), serde(try_from = "alloc::vec::Vec<Segment>"))]
pub struct Segments {
    items: [Segment; MAX_SEGMENTS],
    len: usize,
}

/// Why a list of segments was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SegmentsError {
    /// No segment.
    Empty,
    /// More than [`MAX_SEGMENTS`] (the count).
    TooMany(usize),
}

impl core::fmt::Display for SegmentsError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            SegmentsError::Empty => write!(f, "a sequence needs at least one segment"),
            SegmentsError::TooMany(n) => write!(f, "a sequence holds at most {MAX_SEGMENTS} segments (got {n})"),
        }
    }
}

impl Segments {
    /// The segments of `list`, in order.
    ///
    /// # Errors
    /// An empty list or more than [`MAX_SEGMENTS`].
    pub fn new(list: &[Segment]) -> Result<Self, SegmentsError> {
        if list.is_empty() {
            return Err(SegmentsError::Empty);
        }
        if list.len() > MAX_SEGMENTS {
            return Err(SegmentsError::TooMany(list.len()));
        }
        let mut items = [Segment::Constant { duration_s: 1.0, value: 0.0 }; MAX_SEGMENTS];
        items[..list.len()].copy_from_slice(list);
        Ok(Self { items, len: list.len() })
    }

    /// The segments, in order.
    pub fn as_slice(&self) -> &[Segment] {
        &self.items[..self.len.min(MAX_SEGMENTS)]
    }

    /// Total length in s.
    pub fn duration_s(&self) -> f64 {
        self.as_slice().iter().map(Segment::duration_s).sum()
    }

    /// The setpoint at `t_s` from the sequence's start.
    pub fn sample(&self, t_s: f64) -> Setpoint {
        let segs = self.as_slice();
        let mut start = 0.0;
        for seg in segs {
            let end = start + seg.duration_s();
            if t_s < end {
                return seg.sample((t_s - start).max(0.0));
            }
            start = end;
        }
        // After the end (or no segment): hold the value the last one ends with.
        segs.last().map_or(Setpoint::constant(0.0), |seg| Setpoint::constant(seg.sample(seg.duration_s()).value))
    }
}

#[cfg(feature = "serde")]
impl TryFrom<alloc::vec::Vec<Segment>> for Segments {
    type Error = SegmentsError;
    fn try_from(list: alloc::vec::Vec<Segment>) -> Result<Self, Self::Error> {
        Segments::new(&list)
    }
}

fn sine(offset: f64, amplitude: f64, frequency_hz: f64, phase_rad: f64, t_s: f64) -> Setpoint {
    let w = 2.0 * PI * frequency_hz;
    let ph = w * t_s + phase_rad;
    let (s, c) = (libm::sin(ph), libm::cos(ph));
    Setpoint { value: offset + amplitude * s, rate: amplitude * w * c, accel: -amplitude * w * w * s }
}

fn chirp(offset: f64, amplitude: f64, start_hz: f64, end_hz: f64, duration_s: f64, t_s: f64) -> Setpoint {
    let k = (end_hz - start_hz) / duration_s;
    let (phase, f, df) = if t_s < duration_s {
        (2.0 * PI * (start_hz * t_s + 0.5 * k * t_s * t_s), start_hz + k * t_s, k)
    } else {
        let p_end = 2.0 * PI * (start_hz * duration_s + 0.5 * k * duration_s * duration_s);
        (p_end + 2.0 * PI * end_hz * (t_s - duration_s), end_hz, 0.0)
    };
    let w = 2.0 * PI * f;
    let dw = 2.0 * PI * df;
    let (s, c) = (libm::sin(phase), libm::cos(phase));
    Setpoint { value: offset + amplitude * s, rate: amplitude * w * c, accel: amplitude * (dw * c - w * w * s) }
}

/// The full key of field `name` of a reference read from the table `prefix`
/// (`scenario.reference` + `rise_s` -> `scenario.reference.rise_s`); `prefix`
/// itself for a table not listed.
fn key(prefix: &'static str, name: &'static str) -> &'static str {
    macro_rules! keyed {
        ($p:literal) => {
            keyed!(@ $p, [
                "value", "initial", "final", "time_s", "low", "high", "delay_s", "rise_s", "hold_s", "fall_s",
                "period_s", "offset", "amplitude", "frequency_hz", "phase_rad", "start_hz", "end_hz", "duration_s",
                "segments", "segments.duration_s", "segments.value", "segments.from", "segments.to",
                "segments.offset", "segments.amplitude", "segments.frequency_hz", "segments.phase_rad",
                "segments.start_hz", "segments.end_hz"
            ])
        };
        (@ $p:literal, [$($n:literal),*]) => {
            match name {
                $($n => Some(concat!($p, ".", $n)),)*
                _ => None,
            }
        };
    }
    let found = match prefix {
        "scenario.reference" => keyed!("scenario.reference"),
        "scenario.external_force.force_n" => keyed!("scenario.external_force.force_n"),
        _ => None,
    };
    found.unwrap_or(prefix)
}

impl Reference {
    /// Checks the parameters; `field` names the configuration table
    /// (`scenario.reference`), errors name the key in it
    /// (`scenario.reference.rise_s`). Levels (V, m or N) are checked against the
    /// widest of the three (+/-1e7); [`crate::Scenario::validate`] checks them
    /// against the range of the scenario's mode.
    pub fn validate(&self, field: &'static str) -> Result<(), ParamError> {
        self.validate_levels(field, limit::LEVEL)
    }

    /// As [`Reference::validate`], with the levels checked against `level`.
    pub(crate) fn validate_levels(&self, field: &'static str, level: Limit) -> Result<(), ParamError> {
        let f = |name| key(field, name);
        match *self {
            Reference::Constant { value } => level.check(f("value"), value),
            Reference::Step { initial, final_, time_s } => {
                level.check(f("initial"), initial)?;
                level.check(f("final"), final_)?;
                limit::TIME_S.check(f("time_s"), time_s)
            }
            Reference::Trapezoid { low, high, delay_s, rise_s, hold_s, fall_s, period_s } => {
                level.check(f("low"), low)?;
                level.check(f("high"), high)?;
                limit::TIME_S.check(f("delay_s"), delay_s)?;
                limit::SPAN_S.check(f("rise_s"), rise_s)?;
                limit::TIME_S.check(f("hold_s"), hold_s)?;
                limit::SPAN_S.check(f("fall_s"), fall_s)?;
                limit::SPAN_S.check(f("period_s"), period_s)?;
                if delay_s + rise_s + hold_s + fall_s > period_s * (1.0 + 1e-12) {
                    return Err(ParamError {
                        field: f("period_s"),
                        reason: "must be at least delay_s + rise_s + hold_s + fall_s",
                        value: period_s,
                    });
                }
                Ok(())
            }
            Reference::Sine { offset, amplitude, frequency_hz, phase_rad } => {
                level.check(f("offset"), offset)?;
                level.check(f("amplitude"), amplitude)?;
                limit::FREQUENCY_HZ.check(f("frequency_hz"), frequency_hz)?;
                limit::PHASE_RAD.check(f("phase_rad"), phase_rad)?;
                swing(f("amplitude"), offset, amplitude, level)
            }
            Reference::Chirp { offset, amplitude, start_hz, end_hz, duration_s } => {
                level.check(f("offset"), offset)?;
                level.check(f("amplitude"), amplitude)?;
                limit::FREQUENCY_HZ.check(f("start_hz"), start_hz)?;
                limit::FREQUENCY_HZ.check(f("end_hz"), end_hz)?;
                limit::SPAN_S.check(f("duration_s"), duration_s)?;
                swing(f("amplitude"), offset, amplitude, level)
            }
            Reference::Sequence { ref segments } => {
                if segments.as_slice().is_empty() {
                    return Err(ParamError {
                        field: f("segments"),
                        reason: "a sequence needs at least one segment",
                        value: 0.0,
                    });
                }
                segments.as_slice().iter().try_for_each(|s| s.validate(field, level))
            }
        }
    }
}

/// `offset +/- amplitude` must stay inside `level` too.
fn swing(field: &'static str, offset: f64, amplitude: f64, level: Limit) -> Result<(), ParamError> {
    let a = amplitude.abs();
    if level.check(field, offset + a).is_ok() && level.check(field, offset - a).is_ok() {
        Ok(())
    } else {
        Err(ParamError {
            field,
            reason: "offset +/- amplitude must stay inside the range of the level",
            value: amplitude,
        })
    }
}

impl Signal for Reference {
    fn sample(&self, t_s: f64) -> Setpoint {
        match *self {
            Reference::Constant { value } => Setpoint::constant(value),
            Reference::Step { initial, final_, time_s } => {
                Setpoint::constant(if t_s < time_s { initial } else { final_ })
            }
            Reference::Trapezoid { low, high, delay_s, rise_s, hold_s, fall_s, period_s } => {
                let tau = t_s - period_s * libm::floor(t_s / period_s);
                let span = high - low;
                let t1 = delay_s;
                let t2 = t1 + rise_s;
                let t3 = t2 + hold_s;
                let t4 = t3 + fall_s;
                if tau < t1 {
                    Setpoint::constant(low)
                } else if tau < t2 {
                    Setpoint { value: low + span * (tau - t1) / rise_s, rate: span / rise_s, accel: 0.0 }
                } else if tau < t3 {
                    Setpoint::constant(high)
                } else if tau < t4 {
                    Setpoint { value: high - span * (tau - t3) / fall_s, rate: -span / fall_s, accel: 0.0 }
                } else {
                    Setpoint::constant(low)
                }
            }
            Reference::Sine { offset, amplitude, frequency_hz, phase_rad } => {
                sine(offset, amplitude, frequency_hz, phase_rad, t_s)
            }
            Reference::Chirp { offset, amplitude, start_hz, end_hz, duration_s } => {
                chirp(offset, amplitude, start_hz, end_hz, duration_s, t_s)
            }
            Reference::Sequence { ref segments } => segments.sample(t_s),
        }
    }
}

/// A trajectory sampled at a fixed interval, linearly interpolated; the rate is
/// the slope of the current segment, the acceleration the change of slope.
/// Before the first sample it holds the first value, after the last the last.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampledReference<'a> {
    samples: &'a [f64],
    interval_s: f64,
}

impl<'a> SampledReference<'a> {
    /// Wraps `samples` taken every `interval_s`.
    ///
    /// # Errors
    /// An empty slice, a non-positive interval or a non-finite sample.
    pub fn new(samples: &'a [f64], interval_s: f64) -> Result<Self, ParamError> {
        if samples.is_empty() {
            return Err(ParamError { field: "reference.samples", reason: "must not be empty", value: 0.0 });
        }
        crate::params::positive("reference.interval_s", interval_s)?;
        if let Some(bad) = samples.iter().find(|v| !v.is_finite()) {
            return Err(ParamError { field: "reference.samples", reason: "every sample must be finite", value: *bad });
        }
        Ok(Self { samples, interval_s })
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether there are no samples (never true for a constructed reference).
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The setpoint at sample `i` exactly (`t = i interval_s`): the sample, the
    /// slope of the segment that starts there and the change of slope; from the
    /// last sample on, the last sample held. The same as [`Signal::sample`] at
    /// that time, without rounding the time to an index.
    pub fn at(&self, i: usize) -> Setpoint {
        match (self.samples.get(i), self.samples.get(i + 1)) {
            (Some(&value), Some(_)) => {
                let slope = self.slope(i);
                let prev = if i > 0 { self.slope(i - 1) } else { slope };
                Setpoint { value, rate: slope, accel: (slope - prev) / self.interval_s }
            }
            _ => Setpoint::constant(self.samples.last().copied().unwrap_or(0.0)),
        }
    }

    fn slope(&self, i: usize) -> f64 {
        match (self.samples.get(i), self.samples.get(i + 1)) {
            (Some(a), Some(b)) => (b - a) / self.interval_s,
            _ => 0.0,
        }
    }
}

impl Signal for SampledReference<'_> {
    fn sample(&self, t_s: f64) -> Setpoint {
        let n = self.samples.len();
        let first = self.samples.first().copied().unwrap_or(0.0);
        let last = self.samples.last().copied().unwrap_or(0.0);
        if t_s.is_nan() || t_s < 0.0 {
            return Setpoint::constant(first);
        }
        let pos = t_s / self.interval_s;
        if pos >= (n - 1) as f64 {
            return Setpoint::constant(last);
        }
        let i = libm::floor(pos) as usize;
        let frac = pos - i as f64;
        let a = self.samples[i];
        let b = self.samples[(i + 1).min(n - 1)];
        let slope = self.slope(i);
        let prev = if i > 0 { self.slope(i - 1) } else { slope };
        Setpoint { value: a + (b - a) * frac, rate: slope, accel: (slope - prev) / self.interval_s }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn derivative_check(r: &Reference, t: f64) {
        let h = 1e-6;
        let a = r.sample(t - h);
        let b = r.sample(t + h);
        let s = r.sample(t);
        let rate = (b.value - a.value) / (2.0 * h);
        let accel = (b.rate - a.rate) / (2.0 * h);
        let scale = 1.0 + s.rate.abs();
        assert!((rate - s.rate).abs() < 1e-4 * scale, "rate {rate} vs {}", s.rate);
        let scale = 1.0 + s.accel.abs();
        assert!((accel - s.accel).abs() < 1e-3 * scale, "accel {accel} vs {}", s.accel);
    }

    #[test]
    fn sine_and_chirp_derivatives_match_finite_differences() {
        let sine = Reference::Sine { offset: 24e-6, amplitude: 24e-6, frequency_hz: 5.0, phase_rad: 0.3 };
        let chirp = Reference::Chirp { offset: 1.0, amplitude: 2.0, start_hz: 1.0, end_hz: 50.0, duration_s: 1.0 };
        for t in [0.013, 0.21, 0.5, 0.77, 1.3] {
            derivative_check(&sine, t);
            derivative_check(&chirp, t);
        }
    }

    #[test]
    fn trapezoid_of_experiment_e1() {
        let r = Reference::Trapezoid {
            low: 0.0,
            high: 100.0,
            delay_s: 0.01,
            rise_s: 0.04,
            hold_s: 0.05,
            fall_s: 0.04,
            period_s: 0.2,
        };
        assert_eq!(r.sample(0.005).value, 0.0);
        assert!((r.sample(0.03).value - 50.0).abs() < 1e-9);
        assert_eq!(r.sample(0.03).rate, 2500.0);
        assert_eq!(r.sample(0.07).value, 100.0);
        assert!((r.sample(0.12).value - 50.0).abs() < 1e-9);
        assert_eq!(r.sample(0.19).value, 0.0);
        assert!((r.sample(0.23).value - 50.0).abs() < 1e-9, "periodic");
        assert!(r.validate("r").is_ok());
        let bad = Reference::Trapezoid {
            low: 0.0,
            high: 1.0,
            delay_s: 0.1,
            rise_s: 0.1,
            hold_s: 0.1,
            fall_s: 0.1,
            period_s: 0.2,
        };
        assert!(bad.validate("r").is_err());
    }

    #[test]
    fn sequence_runs_its_segments_in_their_own_time_then_holds() {
        let segs = [
            Segment::Constant { duration_s: 0.1, value: 2.0 },
            Segment::Ramp { duration_s: 0.2, from: 2.0, to: 6.0 },
            Segment::Sine { duration_s: 0.5, offset: 6.0, amplitude: 1.0, frequency_hz: 2.0, phase_rad: 0.0 },
            Segment::Chirp { duration_s: 0.4, offset: 6.0, amplitude: 0.5, start_hz: 1.0, end_hz: 20.0 },
        ];
        let r = Reference::Sequence { segments: Segments::new(&segs).expect("valid") };
        assert!(r.validate("r").is_ok());
        assert_eq!(r.sample(-1.0), Setpoint::constant(2.0));
        assert_eq!(r.sample(0.05), Setpoint::constant(2.0));
        let ramp = r.sample(0.2);
        assert!((ramp.value - 4.0).abs() < 1e-12 && (ramp.rate - 20.0).abs() < 1e-12);
        // The sine starts at its own t = 0: offset, rising.
        let s0 = r.sample(0.3);
        assert!((s0.value - 6.0).abs() < 1e-9 && s0.rate > 0.0);
        assert!((r.sample(0.3 + 0.125).value - 7.0).abs() < 1e-9, "quarter period of 2 Hz");
        // Derivatives of the segments are the segments' own.
        derivative_check(&r, 0.55);
        derivative_check(&r, 0.97);
        // After the end: the chirp's last value, still.
        let end = segs[3].sample(0.4).value;
        assert_eq!(r.sample(1.25), Setpoint::constant(end));
        assert_eq!(r.sample(100.0), Setpoint::constant(end));
        if let Reference::Sequence { segments } = r {
            assert!((segments.duration_s() - 1.2).abs() < 1e-12);
            assert_eq!(segments.as_slice().len(), 4);
        }
    }

    #[test]
    fn sequence_limits_and_bad_segments() {
        assert_eq!(Segments::new(&[]), Err(SegmentsError::Empty));
        let many = [Segment::Constant { duration_s: 0.1, value: 0.0 }; MAX_SEGMENTS + 1];
        assert_eq!(Segments::new(&many), Err(SegmentsError::TooMany(MAX_SEGMENTS + 1)));
        assert!(Segments::new(&many[..MAX_SEGMENTS]).is_ok());
        let zero = Segments::new(&[Segment::Ramp { duration_s: 0.0, from: 0.0, to: 1.0 }]).expect("stored");
        let e = Reference::Sequence { segments: zero }.validate("scenario.reference").expect_err("zero length");
        assert_eq!(e.field, "scenario.reference.segments.duration_s");
        let nan = Segments::new(&[Segment::Constant { duration_s: 1.0, value: f64::NAN }]).expect("stored");
        assert!(Reference::Sequence { segments: nan }.validate("r").is_err());
    }

    #[test]
    fn step_and_constant() {
        let s = Reference::Step { initial: 1.0, final_: 3.0, time_s: 0.5 };
        assert_eq!(s.sample(0.49).value, 1.0);
        assert_eq!(s.sample(0.5).value, 3.0);
        assert_eq!(Reference::Constant { value: 7.0 }.sample(123.0), Setpoint::constant(7.0));
    }

    #[test]
    fn sampled_interpolates_and_holds_ends() {
        let data = [0.0, 1.0, 4.0];
        let r = SampledReference::new(&data, 0.5).expect("valid");
        assert_eq!(r.sample(-1.0).value, 0.0);
        assert!((r.sample(0.25).value - 0.5).abs() < 1e-12);
        assert!((r.sample(0.75).value - 2.5).abs() < 1e-12);
        assert_eq!(r.sample(0.75).rate, 6.0);
        assert_eq!(r.sample(10.0).value, 4.0);
        assert_eq!(r.sample(f64::NAN).value, 0.0);
        assert!(SampledReference::new(&[], 0.1).is_err());
        assert!(SampledReference::new(&[1.0, f64::NAN], 0.1).is_err());
        assert!(SampledReference::new(&[1.0], 0.0).is_err());
        for i in 0..3 {
            let t = i as f64 * 0.5;
            assert_eq!(r.at(i), r.sample(t), "sample {i}");
        }
        assert_eq!(r.at(1), Setpoint { value: 1.0, rate: 6.0, accel: 8.0 });
        assert_eq!(r.at(7), Setpoint::constant(4.0));
    }
}
