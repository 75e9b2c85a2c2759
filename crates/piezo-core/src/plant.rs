//! The simulated rig: the plant of eqs. (1)-(7) behind a first-order amplifier
//! with voltage limits and DAC quantisation, an external force (prescribed, or a
//! spring contact), and position, force and voltage sensors with seeded noise and
//! ADC quantisation.
//!
//! # Integration scheme
//!
//! The state `[x, x', v, v_h]` (position, velocity, amplifier output, hysteresis
//! voltage; the charge follows from `q = C (v - v_h) + T x`) is advanced over
//! each control period in steps, the command held over the period (zero-order
//! hold); `simulator.substeps` sets the time unit `H = Ts / substeps` of the
//! steps (the longest Runge-Kutta sub-step, the spacing of a Taylor step's
//! checks for a reversal). With a loop delay (`loop.delay_s`) the
//! period is two spans with held commands, `[0, delay_s)` with the previous
//! command and `[delay_s, Ts)` with the new one:
//!
//! * the amplifier `v' = (u - v) / tau` is solved exactly;
//! * the hysteresis is not integrated in time: (7) is rate-independent, so along
//!   a motion of one direction `v_h` is a function of the charge drive
//!   `w = C v + T x` alone, which [`crate::duhem::Branch`] evaluates to rounding;
//! * with `simulator.scheme = "exponential"` (the default,
//!   [`crate::params::Scheme`]) the mechanics take one closed-form step per
//!   segment between reversals where there is no contact, no prescribed force
//!   of the environment and no force ramp (the linear part solved exactly, the
//!   branch to second order; `closed_form.rs`, docs/simulator.md), and the Runge-Kutta
//!   sub-steps below elsewhere;
//! * the mechanics take one step of Butcher's seven-stage sixth-order
//!   Runge-Kutta method per sub-step, with `v_h(w)` inside (`simulator.scheme =
//!   "runge_kutta"`); with `simulator.scheme = "taylor"`
//!   ([`crate::params::Scheme`]) they take Taylor steps between reversals where
//!   there is no contact and no prescribed force of the environment: the
//!   position's Taylor polynomial from the recurrence of the mechanics on the
//!   branch to second order, as long as its last terms allow within
//!   [`TAYLOR_TOLERANCE_M`], and the Runge-Kutta sub-steps elsewhere (and where
//!   the branch to second order falls short);
//! * a reversal (the drive `r = w'` changes sign) is located inside the step
//!   (the zero of the Taylor polynomial's drive, or of the cubic through `r` and
//!   `r'` at both ends of a Runge-Kutta sub-step), and the rest of
//!   the sub-step restarts on a new branch the other way, so no step straddles
//!   the discontinuity of (7).
//!
//! Each Runge-Kutta sub-step carries error estimates and is redone shorter (or with the
//! exact branch in the stages) where they exceed their bounds
//! ([`EMBEDDED_TOLERANCE_M`] for the method's embedded estimate,
//! [`STEP_TOLERANCE_M`] for the hysteresis branch's); a Taylor step (scheme
//! `"taylor"`) is as long
//! as its estimate allows, and hands the span to Runge-Kutta sub-steps with the
//! exact branch where the branch's estimate exceeds [`STEP_TOLERANCE_M`]
//! (docs/simulator.md, test `accuracy.rs` against an independent fine solution).
//! The test `runge_kutta_at_default_substeps_agrees_with_16x_finer` checks
//! `scheme = "runge_kutta"` at the default sub-steps against 16x finer ones on
//! every scenario of the reference file (within 1 nm; measured 0.25-0.46 nm at
//! the default 13, 2026-12-13, when it was the default scheme).
//! See `docs/simulator.md`.

use rand_core::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::duhem::{Branch, Duhem, DuhemError};
use crate::kernel::Measurement;
use crate::params::{ParamError, RigParams, Scheme};
use crate::reference::{Reference, Signal};

#[cfg(feature = "serde")]
use serde::Deserialize;

/// The force the environment applies to the stack (compressive positive).
/// (`Copy` and stored in place, as [`Reference`].)
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(Deserialize), serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields))]
pub enum ExternalForce {
    /// No contact.
    #[default]
    None,
    /// A prescribed force `F_ext(t)` in N.
    Prescribed {
        /// The force signal in N.
        force_n: Reference,
    },
    /// A spring contact: `F_ext = k_env (x - x_c)` for `x > x_c`, else 0.
    Contact {
        /// Environment stiffness in N/m.
        stiffness_n_per_m: f64,
        /// Contact position `x_c` in m.
        position_m: f64,
    },
}

impl ExternalForce {
    /// The force in N at time `t_s` and position `x_m`.
    #[inline]
    pub fn force_n(&self, t_s: f64, x_m: f64) -> f64 {
        match self {
            ExternalForce::None => 0.0,
            ExternalForce::Prescribed { force_n } => force_n.sample(t_s).value,
            ExternalForce::Contact { stiffness_n_per_m, position_m } => {
                if x_m > *position_m {
                    stiffness_n_per_m * (x_m - position_m)
                } else {
                    0.0
                }
            }
        }
    }

    /// Checks the parameters.
    pub fn validate(&self) -> Result<(), ParamError> {
        match self {
            ExternalForce::None => Ok(()),
            ExternalForce::Prescribed { force_n } => {
                force_n.validate_levels("scenario.external_force.force_n", crate::params::limit::FORCE_N)
            }
            ExternalForce::Contact { stiffness_n_per_m, position_m } => {
                crate::params::limit::STIFFNESS_ENV
                    .check("scenario.external_force.stiffness_n_per_m", *stiffness_n_per_m)?;
                crate::params::limit::POSITION_M.check("scenario.external_force.position_m", *position_m)
            }
        }
    }
}

/// Why the simulator stopped.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum SimError {
    /// The hysteresis model became ill-posed (paper-notes item 6).
    #[error("plant hysteresis: {0}")]
    Model(#[from] DuhemError),
    /// The hysteresis model became ill-posed on a rig whose parameters make it
    /// only locally well-posed (`a >= 2 b + C`, paper-notes note 10): the
    /// excitation left the domain where (7) has a solution ([`hysteresis_domain`]).
    #[error(
        "plant hysteresis: {error}; the rig's `plant.hysteresis.a_f` = {a_f:.4e} F >= 2 `plant.hysteresis.b_f` + \
         `plant.capacitance_f` = {limit_f:.4e} F, so eq. (7) has a solution only for excitations inside its domain \
         and this one left it (`piezo check-config` gives the domain)"
    )]
    OutsideDomain {
        /// The ill-posed state.
        error: DuhemError,
        /// `a` in F.
        a_f: f64,
        /// `2 b + C` in F.
        limit_f: f64,
    },
    /// The command was NaN or infinite.
    #[error("command is not finite")]
    NonFiniteCommand,
    /// A force given by the caller was NaN or infinite.
    #[error("external force is not finite")]
    NonFiniteForce,
    /// The state left the finite numbers (a parameter set far outside its bounds).
    #[error("plant state is not finite at t = {time_s} s")]
    NonFiniteState {
        /// Simulation time in s.
        time_s: f64,
    },
    /// The error control needed more than [`MAX_STEPS_PER_PERIOD`] sub-steps
    /// in one period (a parameter set far outside its bounds).
    #[error("plant integration needs more than {MAX_STEPS_PER_PERIOD} sub-steps in the period at t = {time_s} s")]
    StepLimit {
        /// Simulation time in s.
        time_s: f64,
    },
}

/// The true state of the plant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantState {
    /// Position `x` in m.
    pub x_m: f64,
    /// Velocity `x'` in m/s.
    pub v_m_per_s: f64,
    /// Amplifier output (voltage at the stack) `v` in V.
    pub voltage_v: f64,
    /// Hysteresis voltage `v_h` in V.
    pub v_h_v: f64,
}

impl PlantState {
    /// Whether every component is finite.
    #[inline]
    pub fn is_finite(&self) -> bool {
        self.x_m.is_finite() && self.v_m_per_s.is_finite() && self.voltage_v.is_finite() && self.v_h_v.is_finite()
    }
}

/// Quantises `value` to `bits` over `[min, max]`, saturating at the ends.
#[inline]
pub fn quantise(value: f64, min: f64, max: f64, bits: u8) -> f64 {
    quantise_lsb(value, min, max, lsb(min, max, bits))
}

/// The step of `bits` over `[min, max]`: `(max - min) / (2^bits - 1)`.
#[inline]
fn lsb(min: f64, max: f64, bits: u8) -> f64 {
    let levels = libm::exp2(f64::from(bits)) - 1.0;
    (max - min) / levels
}

/// [`quantise`] with its step `lsb` ([`lsb`]) given.
#[inline]
fn quantise_lsb(value: f64, min: f64, max: f64, lsb: f64) -> f64 {
    let clamped = value.clamp(min, max);
    min + libm::round((clamped - min) / lsb) * lsb
}

/// Where `r` crosses zero between `(0, r0)` and `(len, r1)`, as a fraction of
/// `len`, from the cubic through both values and slopes `d0`, `d1` (Newton's
/// method from the linear interpolation; the linear one if the cubic fails).
#[inline]
fn crossing(r0: f64, d0: f64, r1: f64, d1: f64, len: f64) -> f64 {
    crossing_to(r0, d0, r1, d1, len, 0.0)
}

/// [`crossing`], Newton's method stopped once its step is within `settle`
/// (a fraction of `len`; with 0 all four steps, as [`crossing`]).
#[inline]
fn crossing_to(r0: f64, d0: f64, r1: f64, d1: f64, len: f64, settle: f64) -> f64 {
    let linear = (r0 / (r0 - r1)).clamp(0.0, 1.0);
    let (m0, m1) = (d0 * len, d1 * len);
    let mut th = linear;
    for _ in 0..4 {
        let (t2, t3) = (th * th, th * th * th);
        let f =
            (2.0 * t3 - 3.0 * t2 + 1.0) * r0 + (t3 - 2.0 * t2 + th) * m0 + (3.0 * t2 - 2.0 * t3) * r1 + (t3 - t2) * m1;
        let df = (6.0 * t2 - 6.0 * th) * (r0 - r1) + (3.0 * t2 - 4.0 * th + 1.0) * m0 + (3.0 * t2 - 2.0 * th) * m1;
        if df == 0.0 || !df.is_finite() {
            return linear;
        }
        let step = f / df;
        th -= step;
        if !(0.0..=1.0).contains(&th) {
            return linear;
        }
        if step.abs() < settle {
            break;
        }
    }
    th
}

/// [`SimulatedRig::integrate_scheme`]'s scheme: [`Scheme::RungeKutta`].
const SCHEME_RUNGE_KUTTA: u8 = 0;
/// [`SimulatedRig::integrate_scheme`]'s scheme: [`Scheme::Taylor`].
const SCHEME_TAYLOR: u8 = 1;
/// [`SimulatedRig::integrate_scheme`]'s scheme: [`Scheme::Exponential`].
const SCHEME_EXPONENTIAL: u8 = 2;

/// A stretch of a control period: start `t` (s), length `h` (s),
/// `r6 = exp(-h / (6 tau))` for the amplifier's exact solution at the nodes, and
/// `force_until` (s): the latest time at which the prescribed force is sampled
/// (just before a jump of the force where the stretch ends at one).
#[derive(Debug, Clone, Copy)]
struct Span {
    t: f64,
    h: f64,
    r6: f64,
    force_until: f64,
}

/// Local error bound of one sub-step, in m of position (velocity errors count
/// as position by `sqrt(m / k)`): a sub-step whose hysteresis-branch estimate
/// exceeds it is redone (docs/simulator.md); the method's embedded estimate,
/// which overestimates the step's error, has its own bound
/// [`EMBEDDED_TOLERANCE_M`].
pub const STEP_TOLERANCE_M: f64 = 1e-11;

/// Bound on the position error that locating a reversal of the hysteresis
/// in a closed-form step (`scheme = "exponential"`) may cost, in m: a reversal
/// time error `delta` leaves `v_h` on the wrong branch over
/// `|w''| delta^2 / 2` of the drive variable, at most `(T / k_e) J |w''| delta^2`
/// of position (`J` the jump of the branch's slope, the factor 2 for the
/// oscillator's overshoot); Newton's method stops once that is below this
/// hundredth of [`STEP_TOLERANCE_M`] (docs/simulator.md, "Reversals").
pub const REVERSAL_TOLERANCE_M: f64 = 1e-2 * STEP_TOLERANCE_M;

/// Bound on the embedded estimate `h (k6 - k5)` of one sub-step, in m of
/// position as [`STEP_TOLERANCE_M`]: that estimate is the error of a
/// fourth-order combination of the stages while the step taken is of sixth
/// order, so it overestimates the step's own error: measured at least 70x
/// (median 435x) on the reference rig and 22x (median 192x) on a light, stiff
/// stack wherever it exceeds a tenth of [`STEP_TOLERANCE_M`], on hard inputs
/// (test
/// `embedded_estimate_against_the_true_step_error`, which also asserts that every
/// sub-step it accepts has a true error within [`STEP_TOLERANCE_M`]). The
/// hysteresis branch's estimate, which is not pessimistic, is held to
/// [`STEP_TOLERANCE_M`] itself (docs/simulator.md, "Error control").
pub const EMBEDDED_TOLERANCE_M: f64 = 1e-10;

/// Most sub-steps in one control period: the error control never spends more
/// (a bounded cost); beyond it the period fails with [`SimError::StepLimit`].
pub const MAX_STEPS_PER_PERIOD: u32 = 200_000;

/// `x^(-1/5)` for the step-size rule, to 1e-5 relative for `x` in
/// `[1e-30, 1e30]` (a first guess from the exponent bits, within 8 %, then
/// three Newton steps on `y^-5 = x`, each taking the relative error `e` to about
/// `3 e^2`: measured 2.6e-6): `libm::pow` was a third of the simulator's time. The rule clamps
/// the factor to `[0.1, 4]` and the error estimate decides acceptance, so the
/// step sizes need no more.
#[inline(always)]
fn inv_fifth_root(x: f64) -> f64 {
    let x = x.clamp(1.0e-30, 1.0e30);
    // log2(y) = -log2(x) / 5, read off the biased exponent and mantissa bits
    // (as i64: x > 0, and the signed conversions are single instructions).
    const ONE: f64 = (1023i64 << 52) as f64;
    let y0 = f64::from_bits((1.2 * ONE - 0.2 * x.to_bits() as i64 as f64) as i64 as u64);
    let newton = |y: f64| {
        let y2 = y * y;
        y * (1.2 - 0.2 * x * (y2 * y2 * y))
    };
    newton(newton(newton(y0)))
}

/// `exp(-x)` for `x >= 0`: the amplifier's decay over a sub-step. Its [5/5]
/// Padé approximant `(E - O) / (E + O)` (`E`, `O` the even and odd parts of
/// `1 + x/2 + x^2/9 + x^3/72 + x^4/1008 + x^5/30240`) where `x < 0.1` (the
/// usual sub-step against the amplifier lag; its error there is below 1e-22,
/// so the result is exp(-x) to rounding), else `libm::exp`.
#[inline(always)]
pub(crate) fn decay(x: f64) -> f64 {
    if x < 0.1 {
        let x2 = x * x;
        let even = 1.0 + x2 * (1.0 / 9.0 + x2 * (1.0 / 1008.0));
        let odd = x * (0.5 + x2 * (1.0 / 72.0 + x2 * (1.0 / 30240.0)));
        (even - odd) / (even + odd)
    } else {
        libm::exp(-x)
    }
}

/// `exp(-x)` for `x >= 0` over a Taylor step (several sub-steps long):
/// [`decay`] where `x < 0.1`; for `x < 3.2` [`decay`] of `x / 32` squared five
/// times (each squaring at most doubles the relative error: within 1e-14,
/// test `long_decay_is_exp`; 1e-12 V on a 100 V step), with no call and one
/// division; else `libm::exp`.
#[inline(always)]
fn decay_long(x: f64) -> f64 {
    if x < 0.1 {
        decay(x)
    } else if x < 3.2 {
        let mut y = decay(x * (1.0 / 32.0));
        for _ in 0..5 {
            y *= y;
        }
        y
    } else {
        libm::exp(-x)
    }
}

/// The largest float below `x` (for `x > 0`).
#[inline]
fn just_below(x: f64) -> f64 {
    if x > 0.0 && x.is_finite() {
        f64::from_bits(x.to_bits() - 1)
    } else {
        x
    }
}

/// The end of one sub-step and its error estimates, in m of position.
#[derive(Debug, Clone, Copy)]
struct Step {
    state: PlantState,
    rk_err_m: f64,
    branch_err_m: f64,
}

/// An external force given by the caller for one period instead of the
/// environment's: `force_n + slope_n_per_s (t - time_s)`.
#[derive(Debug, Clone, Copy)]
struct ForceRamp {
    time_s: f64,
    force_n: f64,
    slope_n_per_s: f64,
}

impl ForceRamp {
    #[inline(always)]
    fn at(&self, t_s: f64) -> f64 {
        self.force_n + self.slope_n_per_s * (t_s - self.time_s)
    }
}

/// Degree of the Taylor polynomial of the position in a Taylor step
/// (docs/simulator.md, "Scheme").
const TAYLOR_DEGREE: usize = 14;

/// The length of the Taylor step's arrays (room for the unrolled recurrence).
const TAYLOR_ARRAY: usize = 17;

/// Bound on a Taylor step's truncation estimate (its last two terms), in m of
/// position as [`STEP_TOLERANCE_M`]: a tenth of it. The step length goes with
/// the 16th root of the bound, so the margin costs little (a tenth: 14 %).
pub const TAYLOR_TOLERANCE_M: f64 = 0.1 * STEP_TOLERANCE_M;

/// Per-rig constants of the Taylor step: the time unit `H = Ts / substeps`,
/// `(-H / tau)^n / n!` (the amplifier's exponential), and the recurrence's
/// coefficients with `1 / ((n + 1) (n + 2))` folded in: `H^2 T / m`,
/// `H^2 k / m`, `H c (n + 1) / m` and `H^2 / m` (so that a coefficient of the
/// recurrence takes one product fewer on its chain of dependent operations).
#[derive(Debug, Clone, Copy)]
struct TaylorConsts {
    unit_s: f64,
    inv_unit: f64,
    amp: [f64; TAYLOR_DEGREE + 1],
    amp_slope: [f64; TAYLOR_DEGREE + 1],
    tr_slope: [f64; TAYLOR_DEGREE + 1],
    drive: [f64; TAYLOR_DEGREE + 1],
    stiffness: [f64; TAYLOR_DEGREE + 1],
    damping: [f64; TAYLOR_DEGREE + 1],
    force: [f64; TAYLOR_DEGREE + 1],
}

impl TaylorConsts {
    fn new(unit_s: f64, tau_s: f64, plant: &crate::params::PlantParams) -> Self {
        let n1 = TAYLOR_DEGREE + 1;
        let (mut amp, mut drive, mut stiffness, mut damping, mut force) = (
            [1.0; TAYLOR_DEGREE + 1],
            [0.0; TAYLOR_DEGREE + 1],
            [0.0; TAYLOR_DEGREE + 1],
            [0.0; TAYLOR_DEGREE + 1],
            [0.0; TAYLOR_DEGREE + 1],
        );
        let l = -unit_s / tau_s;
        for n in 1..n1 {
            amp[n] = amp[n - 1] * l / n as f64;
        }
        let (mut amp_slope, mut tr_slope) = ([0.0; TAYLOR_DEGREE + 1], [0.0; TAYLOR_DEGREE + 1]);
        for n in 0..TAYLOR_DEGREE {
            amp_slope[n] = (n as f64 + 1.0) * amp[n + 1];
            tr_slope[n] = (n as f64 + 1.0) * plant.transformer_ratio_n_per_v;
        }
        let inv_m = 1.0 / plant.mass_kg;
        let h2 = unit_s * unit_s;
        for n in 0..n1 {
            let inv_nn = 1.0 / ((n as f64 + 1.0) * (n as f64 + 2.0));
            drive[n] = h2 * plant.transformer_ratio_n_per_v * inv_m * inv_nn;
            stiffness[n] = h2 * plant.stiffness_n_per_m * inv_m * inv_nn;
            damping[n] = unit_s * plant.damping_n_s_per_m * inv_m * (n as f64 + 1.0) * inv_nn;
            force[n] = h2 * inv_m * inv_nn;
        }
        Self { unit_s, inv_unit: 1.0 / unit_s, amp, amp_slope, tr_slope, drive, stiffness, damping, force }
    }
}

/// `sum c[n] th^n` over `c[0..=TAYLOR_DEGREE]` by Estrin's scheme: pairs, then
/// pairs of pairs with `th^2`, `th^4`, `th^8`, so the chain of dependent
/// operations is four multiply-adds long instead of Horner's fourteen (the
/// same operation count; the Taylor step is bound by that chain's latency).
#[inline(always)]
fn poly(c: &[f64; TAYLOR_ARRAY], th: f64) -> f64 {
    const _: () = assert!(TAYLOR_DEGREE == 14);
    let t2 = th * th;
    let t4 = t2 * t2;
    let t8 = t4 * t4;
    let p = |i: usize| c[i] + c[i + 1] * th;
    let q0 = p(0) + p(2) * t2;
    let q1 = p(4) + p(6) * t2;
    let q2 = p(8) + p(10) * t2;
    let q3 = p(12) + c[14] * t2;
    (q0 + q1 * t4) + (q2 + q3 * t4) * t8
}

/// [`poly`] at two points: two independent chains, which the inlined step
/// interleaves (and which share the coefficients' loads).
#[inline(always)]
fn poly2(c: &[f64; TAYLOR_ARRAY], th: [f64; 2]) -> [f64; 2] {
    [poly(c, th[0]), poly(c, th[1])]
}

/// `poly` and its derivative by `th`, from the derivative's coefficients `dc`
/// (`dc[n] = (n + 1) c[n + 1]`).
#[inline(always)]
fn poly_and_slope(c: &[f64; TAYLOR_ARRAY], dc: &[f64; TAYLOR_ARRAY], th: f64) -> (f64, f64) {
    (poly(c, th), poly(dc, th))
}

/// `(2^log2_y / x)^(1 / n)` for `x > 0`, from 0.5 % below to the value (`inf`
/// for `x` below 1e-300): a first guess of a Taylor step's length, which the
/// step's estimate then checks. No division, so a short chain: `log2 x` from
/// the exponent and mantissa bits (from 0 to 0.0861 below `log2 x`), the
/// quotient lowered by that bound over `n` and by the error of the cubic for
/// `2^f` (7.7e-5) below, and `2^L` as the exponent bits of `floor L` times the
/// cubic on `L - floor L`.
#[inline(always)]
fn root_below(log2_y: f64, x: f64, n: f64) -> f64 {
    if !(x > 1.0e-300) {
        return f64::INFINITY;
    }
    const ONE: f64 = (1023i64 << 52) as f64;
    const INV_SCALE: f64 = 1.0 / (1i64 << 52) as f64;
    let log2_x = (x.to_bits() as i64 as f64 - ONE) * INV_SCALE;
    let l = ((log2_y - log2_x) * (1.0 / n) - (0.0861 / n + 2.0e-4)).clamp(-600.0, 600.0);
    let e = l as i64 - i64::from(l < (l as i64) as f64);
    let f = l - e as f64;
    let frac = 0.999_928_42 + f * (0.695_773_58 + f * (0.226_236_56 + f * 0.077_907_76));
    f64::from_bits(((e + 1023) as u64) << 52) * frac
}

/// `log2` of [`TAYLOR_TOLERANCE_M`] (test `log2_of_the_taylor_tolerance`).
const LOG2_TAYLOR_TOLERANCE: f64 = -39.863_137_138_648_35;

/// The simulated rig.
#[derive(Debug, Clone)]
pub struct SimulatedRig {
    params: RigParams,
    duhem: Duhem,
    environment: ExternalForce,
    state: PlantState,
    command_v: f64,
    time_s: f64,
    sequence: u32,
    rng: Xoshiro256PlusPlus,
    force_override: Option<ForceRamp>,
    inv_tau: f64,
    inv_mass: f64,
    inv_omega: f64,
    drive_floor: f64,
    /// `REVERSAL_TOLERANCE_M / (4 T (b + C))`, in m V / C^2 (the closed-form
    /// step's reversal tolerance per `k_e D D'`).
    settle_per: f64,
    substep_s: f64,
    r6: f64,
    taylor: TaylorConsts,
    branch: Option<Branch>,
    work: StepCount,
    /// The mechanics' constants for `scheme = "exponential"` (the closed form's).
    oscillator: crate::closed_form::Oscillator,
    /// The DAC's step, in V ([`SimulatedRig::dac`]).
    dac_lsb_v: f64,
}

/// The mutable state of [`SimulatedRig::integrate`]'s loop: the plant state,
/// the hysteresis branch and the work count it updates, the time, and the
/// reversals just before (one right before, how many of zero length in a row).
struct Walk<'a> {
    state: &'a mut PlantState,
    current: &'a mut Option<Branch>,
    work: &'a mut StepCount,
    t: f64,
    just_reversed: bool,
    zero_reversals: u32,
}

/// The work of the error control in the last control period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepCount {
    /// Steps taken (accepted): closed-form, Taylor and Runge-Kutta steps.
    pub accepted: u32,
    /// Steps redone: Runge-Kutta sub-steps shorter or with the exact branch, a
    /// Taylor step with the exact branch in Runge-Kutta sub-steps.
    pub rejected: u32,
    /// Steps that ended at a reversal of the hysteresis.
    pub reversals: u32,
    /// The length the error control proposes for the next sub-step, in s.
    pub next_step_s: f64,
}

impl SimulatedRig {
    /// A rig at rest at 0 V, with sensor noise seeded by `seed`.
    ///
    /// # Errors
    /// The first invalid parameter, by name.
    pub fn new(params: RigParams, environment: ExternalForce, seed: u64) -> Result<Self, ParamError> {
        params.validate()?;
        environment.validate()?;
        let p = params.plant;
        let v0 = params.amplifier.voltage_min_v.max(0.0).min(params.amplifier.voltage_max_v);
        let substep_s = params.sample_time_s / f64::from(params.simulator.substeps);
        let mut rig = Self {
            params,
            duhem: Duhem {
                params: p.hysteresis,
                capacitance_f: p.capacitance_f,
                transformer_ratio_n_per_v: p.transformer_ratio_n_per_v,
            },
            environment,
            state: PlantState::default(),
            command_v: v0,
            time_s: 0.0,
            sequence: 0,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
            force_override: None,
            inv_tau: 1.0 / params.amplifier.time_constant_s,
            inv_mass: 1.0 / p.mass_kg,
            inv_omega: libm::sqrt(p.mass_kg / p.stiffness_n_per_m),
            // 1e-9 of the drive of a full-range voltage change in one period.
            drive_floor: 1.0e-9 * p.capacitance_f * (params.amplifier.voltage_max_v - params.amplifier.voltage_min_v)
                / params.sample_time_s,
            settle_per: REVERSAL_TOLERANCE_M
                / (4.0 * p.transformer_ratio_n_per_v * (p.hysteresis.b_f + p.capacitance_f)),
            substep_s,
            r6: libm::exp(-substep_s / (6.0 * params.amplifier.time_constant_s)),
            taylor: TaylorConsts::new(substep_s, params.amplifier.time_constant_s, &p),
            branch: None,
            work: StepCount { next_step_s: substep_s, ..StepCount::default() },
            oscillator: crate::closed_form::Oscillator::new(
                p.mass_kg,
                p.damping_n_s_per_m,
                p.stiffness_n_per_m,
                p.transformer_ratio_n_per_v,
                p.capacitance_f,
                1.0 / params.amplifier.time_constant_s,
            ),
            dac_lsb_v: lsb(params.amplifier.voltage_min_v, params.amplifier.voltage_max_v, params.amplifier.dac_bits),
        };
        rig.state.voltage_v = v0;
        rig.state.x_m = (p.transformer_ratio_n_per_v * v0 - environment.force_n(0.0, 0.0)) / p.stiffness_n_per_m;
        Ok(rig)
    }

    /// The work of the error control in the last period ([`SimulatedRig::advance`]).
    pub fn step_count(&self) -> StepCount {
        self.work
    }

    /// The parameters.
    pub fn params(&self) -> &RigParams {
        &self.params
    }

    /// The true state.
    pub fn state(&self) -> &PlantState {
        &self.state
    }

    /// Simulation time in s.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// The true external force now, in N.
    pub fn external_force_n(&self) -> f64 {
        self.environment.force_n(self.time_s, self.state.x_m)
    }

    /// The true charge `q` now, in C.
    pub fn charge_c(&self) -> f64 {
        self.duhem.charge_c(self.state.voltage_v, self.state.v_h_v, self.state.x_m)
    }

    /// The command after the DAC: clamped to the amplifier range and quantised.
    #[inline]
    pub fn dac(&self, command_v: f64) -> f64 {
        let a = &self.params.amplifier;
        quantise_lsb(command_v, a.voltage_min_v, a.voltage_max_v, self.dac_lsb_v)
    }

    /// Where the prescribed force jumps inside `(t0, t1)`, if it does (a step
    /// of the force): sub-steps end there.
    #[inline]
    fn environment_jump(&self, t0: f64, t1: f64) -> Option<f64> {
        match (self.force_override, &self.environment) {
            (None, ExternalForce::Prescribed { force_n: Reference::Step { time_s, .. } })
                if *time_s > t0 && *time_s < t1 =>
            {
                Some(*time_s)
            }
            _ => None,
        }
    }

    /// The charge drive `r = w' = C v' + T x'` (in A) at amplifier output `v`
    /// and velocity `xd` under command `u`.
    #[inline(always)]
    fn drive(&self, v: f64, xd: f64, u: f64) -> f64 {
        let p = &self.params.plant;
        p.capacitance_f * (u - v) * self.inv_tau + p.transformer_ratio_n_per_v * xd
    }

    /// One sub-step over `span` from `s` under command `u`, with the hysteresis
    /// on `branch`. With `watch = Some((r0, dir, floor))` (the drive at the
    /// start, the direction of the branch, a negligible drive), a drive against
    /// `dir` by more than `floor` at the node 2/3 or at
    /// the end ends the step with `Err(theta)`, the fraction of the step where
    /// the drive crosses zero ([`crossing`]). (A check at the node 1/3, where
    /// the stage is only first-order, was measured to locate worse.)
    ///
    /// The amplifier `v' = (u - v) / tau` is solved exactly; `v_h` is the branch's
    /// function of `w = C v + T x` ([`crate::duhem::Branch`]): to second order
    /// in the stages, or exactly with `EXACT`; the mechanics
    /// `m x'' + c x' + k x = T (v - v_h) - F_ext` take one step of Butcher's
    /// seven-stage sixth-order Runge-Kutta method (Butcher 1964; nodes
    /// 0, 1/3, 2/3, 1/3, 1/2, 1/2, 1). The step's error estimates come with the
    /// result ([`Step`]).
    #[inline(always)]
    fn substep<const CONTACT: bool, const EXACT: bool>(
        &self,
        s: &PlantState,
        branch: &Branch,
        span: Span,
        u: f64,
        watch: Option<(f64, f64, f64)>,
    ) -> Result<Step, f64> {
        let Span { t, h, r6, force_until } = span;
        let p = &self.params.plant;
        let (cap, tr) = (p.capacitance_f, p.transformer_ratio_n_per_v);
        let inv_m = self.inv_mass;
        let (c_m, k_m, t_m) = (p.damping_n_s_per_m * inv_m, p.stiffness_n_per_m * inv_m, tr * inv_m);
        // Amplifier output at the nodes 0, 1/3, 1/2, 2/3, 1: u + (v0 - u) exp(-c h / tau).
        let dv = s.voltage_v - u;
        let r3 = r6 * r6;
        let r2 = r3 * r6;
        let (v0, v13, v12, v23, v1) = (s.voltage_v, u + dv * r3, u + dv * r2, u + dv * r3 * r3, u + dv * r3 * r3 * r3);
        // Butcher's tableau, as products (a division by a constant is not folded).
        const THIRD: f64 = 1.0 / 3.0;
        const TWO_THIRDS: f64 = 2.0 / 3.0;
        const A4: [f64; 3] = [1.0 / 12.0, 1.0 / 3.0, -1.0 / 12.0];
        const A5: [f64; 4] = [-1.0 / 16.0, 9.0 / 8.0, -3.0 / 16.0, -3.0 / 8.0];
        const A6: [f64; 4] = [9.0 / 8.0, -3.0 / 8.0, -3.0 / 4.0, 0.5];
        const A7: [f64; 5] = [9.0 / 44.0, -9.0 / 11.0, 63.0 / 44.0, 18.0 / 11.0, -16.0 / 11.0];
        const B: [f64; 3] = [11.0 / 120.0, 27.0 / 40.0, -4.0 / 15.0];
        // The stages' acceleration. With the branch to second order,
        // v_h = v_h0 + u + c2 u^2, u = ub(v) + bx x, the mechanics read
        // x'' = K(v, F) - kx x - c_m x' - t_m c2 u^2: the constant and linear parts
        // are folded per node, which keeps the dependency chain of a stage short.
        let (w0, v_h0, inv_d0, c2) = branch.quadratic();
        let bx = tr * inv_d0;
        let kx = k_m + t_m * bx;
        let pc2 = t_m * c2;
        // The external force at the nodes: held, prescribed, or (contact) from
        // the stage's position.
        let forces = match (self.force_override, &self.environment) {
            (Some(f), _) => [f.at(t), f.at(t + THIRD * h), f.at(t + 0.5 * h), f.at(t + TWO_THIRDS * h), f.at(t + h)],
            (None, ExternalForce::Prescribed { force_n }) => [
                force_n.sample(t.min(force_until)).value,
                force_n.sample((t + THIRD * h).min(force_until)).value,
                force_n.sample((t + 0.5 * h).min(force_until)).value,
                force_n.sample((t + TWO_THIRDS * h).min(force_until)).value,
                force_n.sample((t + h).min(force_until)).value,
            ],
            (None, ExternalForce::None | ExternalForce::Contact { .. }) => [0.0; 5],
        };
        let node = |v: f64, f: f64| -> (f64, f64, f64) {
            let ub = (cap * v - w0) * inv_d0;
            if EXACT {
                (cap * v, t_m * v - f * inv_m, 0.0)
            } else {
                (ub, t_m * (v - v_h0 - ub) - f * inv_m, 0.0)
            }
        };
        let n0 = node(v0, forces[0]);
        let n13 = node(v13, forces[1]);
        let n12 = node(v12, forces[2]);
        let n23 = node(v23, forces[3]);
        let n1 = node(v1, forces[4]);
        let accel = |x: f64, xd: f64, n: (f64, f64, f64)| -> f64 {
            let mut a = if EXACT {
                n.1 - t_m * branch.v_h(n.0 + tr * x) - k_m * x - c_m * xd
            } else {
                let u = n.0 + bx * x;
                n.1 - kx * x - c_m * xd - pc2 * (u * u)
            };
            if CONTACT {
                a -= self.environment.force_n(0.0, x) * inv_m;
            }
            a
        };
        let (x, xd) = (s.x_m, s.v_m_per_s);
        let (h13, h23) = (THIRD * h, TWO_THIRDS * h);
        let ha4 = [h * A4[0], h * A4[1], h * A4[2]];
        let ha5 = [h * A5[0], h * A5[1], h * A5[2], h * A5[3]];
        let ha6 = [h * A6[0], h * A6[1], h * A6[2], h * A6[3]];
        let ha7 = [h * A7[0], h * A7[1], h * A7[2], h * A7[3], h * A7[4]];
        // Stage i: position from the stage velocities, velocity from the stage
        // accelerations; the newest term is added last (shortest chain).
        let a1 = accel(x, xd, n0);
        let (x2, xd2) = (x + h13 * xd, xd + h13 * a1);
        let a2 = accel(x2, xd2, n13);
        let (x3, xd3) = (x + h23 * xd2, xd + h23 * a2);
        let a3 = accel(x3, xd3, n23);
        // The drive r = C v' + T x' and its slope r' = -C v' / tau + T x''.
        let inv_tau = self.inv_tau;
        let drive = |v: f64, xd: f64| self.drive(v, xd, u);
        let slope = |v: f64, a: f64| -cap * (u - v) * inv_tau * inv_tau + tr * a;
        if let Some((r0, dir, floor)) = watch {
            let r23 = drive(v23, xd3);
            if r23 * dir < -floor {
                return Err(TWO_THIRDS * crossing(r0, slope(v0, a1), r23, slope(v23, a3), h23));
            }
        }
        let x4 = (x + ha4[0] * xd + ha4[1] * xd2) + ha4[2] * xd3;
        let xd4 = (xd + ha4[0] * a1 + ha4[1] * a2) + ha4[2] * a3;
        let a4 = accel(x4, xd4, n13);
        let x5 = (x + ha5[0] * xd + ha5[1] * xd2 + ha5[2] * xd3) + ha5[3] * xd4;
        let xd5 = (xd + ha5[0] * a1 + ha5[1] * a2 + ha5[2] * a3) + ha5[3] * a4;
        let a5 = accel(x5, xd5, n12);
        let x6 = (x + ha6[0] * xd2 + ha6[1] * xd3 + ha6[2] * xd4) + ha6[3] * xd5;
        let xd6 = (xd + ha6[0] * a2 + ha6[1] * a3 + ha6[2] * a4) + ha6[3] * a5;
        let a6 = accel(x6, xd6, n12);
        let x7 = (x + ha7[0] * xd + ha7[1] * xd2 + ha7[2] * xd3 + ha7[3] * xd4) + ha7[4] * xd6;
        let xd7 = (xd + ha7[0] * a1 + ha7[1] * a2 + ha7[2] * a3 + ha7[3] * a4) + ha7[4] * a6;
        let a7 = accel(x7, xd7, n1);
        let x_end = x + h * (B[0] * (xd + xd7) + B[1] * (xd3 + xd4) + B[2] * (xd5 + xd6));
        let xd_end = xd + h * (B[0] * (a1 + a7) + B[1] * (a3 + a4) + B[2] * (a5 + a6));
        if let Some((r0, dir, floor)) = watch {
            let r1 = drive(v1, xd_end);
            if r1 * dir < -floor {
                return Err(crossing(r0, slope(v0, a1), r1, slope(v1, a7), h));
            }
        }
        let w_end = cap * v1 + tr * x_end;
        let v_h_end = branch.v_h(w_end);
        // The error estimates: the stages 5 and 6 share the node 1/2, and
        // h (k6 - k5) is the method's embedded error estimate of fourth order
        // (the one combination of its stages that satisfies the conditions of
        // order four but not five); and the quadratic branch of the stages
        // against the exact one at the end, as the position a force of that
        // size moves the mass over the step.
        let rk_err_m = (h * (xd6 - xd5)).abs().max((h * (a6 - a5)).abs() * self.inv_omega);
        let branch_err_m = if EXACT {
            0.0
        } else {
            let ue = (w_end - w0) * inv_d0;
            (v_h0 + ue + c2 * ue * ue - v_h_end).abs() * t_m * 0.5 * h * h
        };
        Ok(Step {
            state: PlantState { x_m: x_end, v_m_per_s: xd_end, voltage_v: v1, v_h_v: v_h_end },
            rk_err_m,
            branch_err_m,
        })
    }

    /// One Taylor step from `s` under command `u` on `branch` with the branch to
    /// second order (as [`SimulatedRig::substep`]'s stages) and the external
    /// force `force = (F, F')` linear over the step: the position's Taylor
    /// polynomial of degree [`TAYLOR_DEGREE`] from the recurrence of the
    /// mechanics (the amplifier's exponential and the square of the branch's
    /// increment by their series), as long as its last two terms allow within
    /// [`TAYLOR_TOLERANCE_M`] and at most `remaining`. With `watch` (as
    /// [`SimulatedRig::substep`]) the drive `r = C v' + T x'` of the polynomial is
    /// checked at least every `2 Ts / (3 substeps)`, and a step that sees it turn
    /// against `dir` ends where it crosses zero (`reversal`; Newton's method on
    /// the drive's polynomial, kept inside the bracket). None where the
    /// polynomial does not serve (non-finite, or too short a step): the caller
    /// takes Runge-Kutta sub-steps.
    #[inline(always)]
    fn taylor_step(
        &self,
        s: &PlantState,
        branch: &Branch,
        u: f64,
        remaining: f64,
        force: (f64, f64),
        watch: Option<(f64, f64, f64)>,
    ) -> Option<(Step, f64, bool)> {
        const N: usize = TAYLOR_DEGREE;
        let tc = &self.taylor;
        let hh = tc.unit_s;
        let p = &self.params.plant;
        let (cap, tr) = (p.capacitance_f, p.transformer_ratio_n_per_v);
        let t_m = tr * self.inv_mass;
        // In the time unit H: X_n = x_n H^n, the recurrence
        // (n + 1)(n + 2) X_{n+2} = H^2 (t_m (V_n - U_n - c2 S_n) - k_m X_n - F_n / m) - H c_m (n + 1) X_{n+1}
        // with U the branch's increment (w - w0) / D0 and S = U^2 (`tc` holds
        // the coefficients over (n + 1)(n + 2)).
        let (w0, v_h0, inv_d0, c2) = branch.quadratic();
        let (cap_d, tr_d) = (cap * inv_d0, tr * inv_d0);
        let dv = s.voltage_v - u;
        let mut x = [0.0; TAYLOR_ARRAY];
        let mut uu = [0.0; TAYLOR_ARRAY];
        x[0] = s.x_m;
        x[1] = s.v_m_per_s * hh;
        // n = 0 and 1.
        uu[0] = (cap * s.voltage_v + tr * x[0] - w0) * inv_d0;
        x[2] = tc.drive[0] * (s.voltage_v - v_h0 - uu[0] - c2 * (uu[0] * uu[0]))
            - tc.stiffness[0] * x[0]
            - tc.force[0] * force.0
            - tc.damping[0] * x[1];
        let v1 = dv * tc.amp[1];
        uu[1] = cap_d * v1 + tr_d * x[1];
        x[3] = tc.drive[1] * (v1 - uu[1] - c2 * (2.0 * uu[0] * uu[1]))
            - tc.stiffness[1] * x[1]
            - tc.force[1] * hh * force.1
            - tc.damping[1] * x[2];
        // From n = 2 on, with S_n = 2 U_0 U_n + (the older products) and
        // U_n = (C V_n + T X_n) / D0, the terms in X_n are collected into one
        // coefficient per n (formed off the chain), so the chain from one
        // coefficient to the next is a product and a difference.
        let coef = 1.0 + 2.0 * c2 * uu[0];
        let (coef_t, free_v) = (coef * tr_d, dv * (1.0 - coef * cap_d));
        // Unrolled (constant bounds of the convolution of the older products).
        macro_rules! term {
            ($($n:literal)*) => {$(
                if $n <= N - 2 {
                    const K: usize = $n;
                    if K >= 3 {
                        uu[K - 1] = cap_d * (dv * tc.amp[K - 1]) + tr_d * x[K - 1];
                    }
                    let mut older = 0.0;
                    for i in 1..K.div_ceil(2) {
                        older += uu[i] * uu[K - i];
                    }
                    older *= 2.0;
                    if K % 2 == 0 {
                        older += uu[K / 2] * uu[K / 2];
                    }
                    x[K + 2] = tc.drive[K] * (tc.amp[K] * free_v - c2 * older) - (tc.drive[K] * coef_t + tc.stiffness[K]) * x[K]
                        - tc.damping[K] * x[K + 1];
                }
            )*};
        }
        term!(2 3 4 5 6 7 8 9 10 11 12);
        // The step: the last two terms of the position and of the velocity (as
        // position by sqrt(m / k)) within the bound.
        let kappa = self.inv_omega / hh;
        let nf = N as f64;
        let (cn, cn1) = (x[N].abs(), x[N - 1].abs());
        if !(cn.is_finite() && cn1.is_finite()) {
            return None;
        }
        let est = |th: f64| {
            // th^(N-2) by multiplication (`powi` is std only: the kernel builds without it).
            let p2 = (2..N).fold(1.0, |p, _| p * th);
            let (p1, p0) = (p2 * th, p2 * th * th);
            (cn * p0 + cn1 * p1).max(kappa * (nf * cn * p1 + (nf - 1.0) * cn1 * p2))
        };
        let tol = TAYLOR_TOLERANCE_M;
        let th_a = root_below(LOG2_TAYLOR_TOLERANCE, 2.0 * cn * (nf * kappa).max(1.0), nf);
        let th_b = root_below(LOG2_TAYLOR_TOLERANCE, 2.0 * cn1 * ((nf - 1.0) * kappa).max(1.0), nf - 1.0);
        let rest = remaining / hh;
        let mut th = th_a.min(th_b);
        if rest - th < 1.0e-3 * (self.substep_s / hh) {
            th = rest;
        }
        let mut tries = 0;
        while est(th) > tol {
            th *= 0.8;
            tries += 1;
            if tries > 8 {
                return None;
            }
        }
        if !(th > 1.0e-3) {
            return None;
        }
        // The drive in units of 1 / H: sum d_k th^k, d_k = (k + 1) W_{k+1}
        // with W_n = C V_n + T X_n (times the branch's direction).
        let mut reversal = false;
        if let Some((_, dir, floor)) = watch {
            let mut d = [0.0; TAYLOR_ARRAY];
            let cdv = cap * dv;
            for k in 0..N {
                d[k] = tc.amp_slope[k] * cdv + tc.tr_slope[k] * x[k + 1];
            }
            let fl = -floor * hh;
            // ceil(1.5 th) in [1, 64] checks, two at a time.
            let c = (th * 1.5).clamp(1.0, 64.0);
            let checks = (c as u32 + u32::from(((c as u32) as f64) < c)) as f64;
            let (mut lo, mut g_lo) = (0.0, d[0] * dir);
            let mut i = 1.0;
            let mut hit = None;
            while i <= checks {
                let t = [th * i / checks, th * (i + 1.0).min(checks) / checks];
                let g = poly2(&d, t);
                let g = [g[0] * dir, g[1] * dir];
                if g[0] < fl {
                    hit = Some((lo, g_lo, t[0], g[0]));
                    break;
                }
                if g[1] < fl {
                    hit = Some((t[0], g[0], t[1], g[1]));
                    break;
                }
                (lo, g_lo) = (t[1], g[1]);
                i += 2.0;
            }
            if let Some((mut a, ga, mut b, gb)) = hit {
                // The first zero in (a, b]: Newton's method on the polynomial
                // from the secant's point, kept inside the bracket (bisection
                // where a step would leave it).
                if ga <= 0.0 {
                    th = a;
                } else {
                    let mut dd = [0.0; TAYLOR_ARRAY];
                    for k in 0..N - 1 {
                        dd[k] = (k as f64 + 1.0) * d[k + 1];
                    }
                    let tol_th = 1.0e-10 * b;
                    let mut c = (a * gb - b * ga) / (gb - ga);
                    for _ in 0..60 {
                        let (gc, sc) = poly_and_slope(&d, &dd, c);
                        let gc = gc * dir;
                        if gc > 0.0 {
                            a = c;
                        } else {
                            b = c;
                        }
                        if gc == 0.0 {
                            break;
                        }
                        let mut next = c - gc / (sc * dir);
                        if !(next > a && next < b) {
                            next = 0.5 * (a + b);
                        }
                        // Quadratic convergence: after a step of 1e-10 the
                        // iterate is at rounding.
                        let done = (next - c).abs() <= tol_th;
                        c = next;
                        if done || b - a <= 1.0e-3 * tol_th {
                            break;
                        }
                    }
                    th = c;
                }
                reversal = true;
            }
        }
        let h = th * hh;
        let x_end = poly(&x, th);
        let mut xv = [0.0; TAYLOR_ARRAY];
        for n in 1..=N {
            xv[n - 1] = n as f64 * x[n];
        }
        let xd_end = poly(&xv, th) * tc.inv_unit;
        let v_end = u + dv * decay_long(h * self.inv_tau);
        let w_end = cap * v_end + tr * x_end;
        let v_h_end = branch.v_h(w_end);
        let ue = (w_end - w0) * inv_d0;
        let branch_err_m = (v_h0 + ue + c2 * ue * ue - v_h_end).abs() * t_m * 0.5 * h * h;
        Some((
            Step {
                state: PlantState { x_m: x_end, v_m_per_s: xd_end, voltage_v: v_end, v_h_v: v_h_end },
                rk_err_m: est(th),
                branch_err_m,
            },
            h,
            reversal,
        ))
    }

    /// One closed-form step (`scheme = "exponential"`, docs/simulator.md,
    /// "Scheme") from `s` under command `u` on `branch` (made at `s`) with the
    /// external force `force_n` held: the closed form ([`Closed`]); its end,
    /// the next reversal or the end of the span (`remaining`),
    /// ([`SimulatedRig::closed_form_end`]); the quadratic branch's error
    /// there, as position (`|dv_h| T min(h^2 / 2m, 1 / k_e)`), against
    /// [`STEP_TOLERANCE_M`], the step shortened (the closed form kept, its end
    /// evaluated again) while it exceeds that. None where the closed form does
    /// not serve (an oscillator not clearly underdamped, a non-finite
    /// coefficient, a step the estimate keeps shortening): the caller takes
    /// Runge-Kutta sub-steps.
    ///
    /// [`Closed`]: crate::closed_form::Closed
    #[inline(never)]
    #[allow(clippy::too_many_arguments)]
    fn exponential_step(
        &self,
        s: &PlantState,
        branch: &Branch,
        u: f64,
        remaining: f64,
        force_n: f64,
        watch: Option<(f64, f64, f64)>,
        just_reversed: bool,
    ) -> Option<(Step, f64, bool)> {
        use crate::closed_form::{cexp, Closed};
        let p = &self.params.plant;
        let (cap, tr) = (p.capacitance_f, p.transformer_ratio_n_per_v);
        let lam = self.inv_tau;
        let quad = branch.quadratic();
        let cl = Closed::new(&self.oscillator, s.x_m, s.v_m_per_s, s.voltage_v, u, force_n, quad)?;
        let (w0, v_h0, inv_d0, c2) = quad;
        let k_e = p.stiffness_n_per_m + tr * tr * inv_d0;
        let (mut h, mut end, mut reversal) = match watch {
            Some((_, dir, floor)) => {
                // The jump of the branch's slope dv_h/dw at a reversal, bound
                // by twice `1 / D + 1 / D'` (`D' = 2 (b + C) - D` the
                // coefficient the other way), for the reversal's tolerance
                // `REVERSAL_TOLERANCE_M k_e / (T jump)`: with `D + D' = 2 (b + C)`
                // that is `k_e D D'` times `settle_per`, no division.
                let d0 = branch.denominator_f();
                let d_back = 2.0 * (p.hysteresis.b_f + cap) - d0;
                let settle = if d_back > 0.0 { self.settle_per * k_e * (d0 * d_back) } else { 0.0 };
                let (h, e, ea, reversal) = self.closed_form_end(&cl, remaining, dir, floor, just_reversed, settle);
                (h, Some((e, ea)), reversal)
            }
            None => (remaining, None, false),
        };
        let t_m = tr * self.inv_mass;
        let h_min = 1.0e-3 * self.substep_s;
        for _ in 0..12 {
            let (e, ea) = end.take().unwrap_or_else(|| (cexp(cl.p.scale(h)), decay_long(lam * h)));
            let (x_end, xd_end) = cl.at(h, ea, e);
            let v_end = u + (s.voltage_v - u) * ea;
            let w_end = cap * v_end + tr * x_end;
            let v_h_end = branch.v_h(w_end);
            let ue = (w_end - w0) * inv_d0;
            let dvh = (v_h0 + ue + c2 * ue * ue - v_h_end).abs();
            let branch_err_m = dvh * (t_m * 0.5 * h * h).min(tr / k_e);
            if !branch_err_m.is_finite() {
                return None;
            }
            if branch_err_m <= STEP_TOLERANCE_M {
                let state = PlantState { x_m: x_end, v_m_per_s: xd_end, voltage_v: v_end, v_h_v: v_h_end };
                return Some((Step { state, rk_err_m: 0.0, branch_err_m }, h, reversal));
            }
            // Shorter: the error goes with the cube of the branch's increment.
            h *= (0.9 * libm::cbrt(STEP_TOLERANCE_M / branch_err_m)).clamp(0.1, 0.9);
            reversal = false;
            if h < h_min {
                return None;
            }
        }
        None
    }

    /// Where the closed-form step `cl` from the span's start ends, at most
    /// `h` later: at the first reversal (the drive against `dir` by more than
    /// `floor`; right after a reversal, `just_reversed`, the next one), or at
    /// `h`. Returns that length, `e^{pt}` and `e^{-lam t}` there, and whether
    /// it is a reversal. The drive is checked on a grid at least every
    /// `1 / (2 |p|)` and `tau / 2` (the modes' rates; not the sub-steps'
    /// `2 Ts / (3 substeps)`, which the closed form does not have); a reversal is
    /// located from the cubic through the drive and its slope at the bracket's
    /// ends ([`crossing`]), then by Newton's method on the closed form.
    #[inline(always)]
    fn closed_form_end(
        &self,
        cl: &crate::closed_form::Closed,
        h: f64,
        dir: f64,
        floor: f64,
        just_reversed: bool,
        settle: f64,
    ) -> (f64, crate::closed_form::Cx, f64, bool) {
        use crate::closed_form::{cexp_step, Cx};
        use core::ops::Mul;
        let lam = self.inv_tau;
        // At most 1 / (2 |p|) and tau / 2 apart (a drive's excursion past zero
        // 0.85 / |p| long was missed at 1 / |p| on the noise to Nyquist of
        // tests/accuracy.rs). Until 2026-12-25 also every 2 H / 3, as the
        // other schemes, which set the grid on the reference rig (13
        // sub-steps): the same results on the fine replay and the hard inputs
        // without it.
        let rate = 2.0 * libm::sqrt(cl.p.norm_sqr()).max(lam);
        let c = (h * rate).min(4096.0);
        let n = ((c as u32 + u32::from(((c as u32) as f64) < c)).max(1)) as f64;
        let dt = h / n;
        let ed = cexp_step(cl.p.scale(dt));
        let ead = decay_long(lam * dt);
        let (mut e, mut ea) = (Cx::new(1.0, 0.0), 1.0);
        // The drive and its slope at the last grid point (against `dir`).
        let (g0, s0) = cl.drive_and_slope_at_start();
        let (mut g_lo, mut s_lo) = (g0 * dir, s0 * dir);
        // Grid points where a bound on the drive's curvature proves the drive
        // positive from the last evaluated point (`g + s d - M2 d^2 / 2 > 0`
        // for `d` up to `skip`) are not evaluated: `e` and `e^{-lam t}` are
        // carried through them by the same products, and the point before one
        // that turns the drive is evaluated when it was skipped, so the
        // bracket and all after it are the same as with every point evaluated.
        let m2 = cl.drive_curvature_bound(h);
        let inv_m2_dt = 1.0 / (m2 * dt);
        let skip = |g: f64, s: f64| {
            if g > 0.0 && m2 > 0.0 && m2.is_finite() {
                (s + libm::sqrt(s * s + 2.0 * m2 * g)) * inv_m2_dt
            } else {
                0.0
            }
        };
        let mut next_eval = skip(g_lo, s_lo);
        // The next grid point.
        let mut i = 1.0;
        loop {
            // The points the bound clears: passed by the products alone.
            let first = i;
            while i < next_eval && i <= n {
                e = e.mul(ed);
                ea *= ead;
                i += 1.0;
            }
            if i > n {
                break;
            }
            // The point before this one (the last evaluated one unless skipped).
            let lo_known = i == first;
            let lo = dt * (i - 1.0);
            let e1 = e.mul(ed);
            let ea1 = ea * ead;
            let t1 = dt * i;
            // (The drive's linear modes alone miss a short excursion of
            // the drive past zero on the noise to Nyquist of
            // tests/accuracy.rs: all of it is checked.)
            let (g1, s1) = cl.drive_and_slope(t1, ea1, e1);
            let (g1, s1) = (g1 * dir, s1 * dir);
            if g1 < -floor {
                if !lo_known {
                    let (g, s) = cl.drive_and_slope(lo, ea, e);
                    (g_lo, s_lo) = (g * dir, s * dir);
                }
                // Right after a reversal the drive's sign at the start is
                // rounding: the zero sought is the next one.
                let fresh = lo == 0.0 && just_reversed;
                let (tt, et, eat) = if g_lo > 0.0 || fresh {
                    let start = if fresh {
                        0.5 * t1
                    } else {
                        // (To a tenth of the grid step: Newton's method on the
                        // closed form follows; tighter, the cubic's further
                        // steps cost more than they spare it.)
                        lo + dt * crossing_to(g_lo, s_lo, g1, s1, dt, 0.1)
                    };
                    self.refine_reversal(cl, (lo, t1), start, (e, ea), dir, settle, h)
                } else {
                    (lo, e, ea)
                };
                return (tt, et, eat, true);
            }
            next_eval = i + skip(g1, s1);
            (g_lo, s_lo) = (g1, s1);
            e = e1;
            ea = ea1;
            i += 1.0;
        }
        (h, e, ea, false)
    }

    /// The reversal in `bracket = (lo, hi)` of the closed-form step `cl` (the
    /// drive, times `dir`, positive at `lo` or just reversed there, below zero
    /// at `hi`), by Newton's method on the closed form from `start`, kept
    /// inside the bracket (bisection where a Newton step leaves it), until the
    /// reversal's time error costs at most `settle` (docs/simulator.md,
    /// "Reversals"). `at_lo` is `(e^{p lo}, e^{-lam lo})`; `h` the step's
    /// length (the bracket's resolution is relative to it). Returns the time
    /// found, and `e^{pt}` and `e^{-lam t}` there.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn refine_reversal(
        &self,
        cl: &crate::closed_form::Closed,
        bracket: (f64, f64),
        start: f64,
        at_lo: (crate::closed_form::Cx, f64),
        dir: f64,
        settle: f64,
        h: f64,
    ) -> (f64, crate::closed_form::Cx, f64) {
        use crate::closed_form::{cexp_step, cexp_tiny};
        use core::ops::Mul;
        let lam = self.inv_tau;
        let p2 = cl.p.norm_sqr();
        let (lo, (e, ea)) = (bracket.0, at_lo);
        let (mut a, mut b) = bracket;
        let mut tt = start;
        let (mut et, mut eat) = (e, ea);
        let mut from: Option<f64> = None;
        for _ in 0..40 {
            match from {
                Some(t_prev) if p2 * (tt - t_prev) * (tt - t_prev) < 1.0e-6 => {
                    let d = tt - t_prev;
                    et = et.mul(cexp_tiny(cl.p.scale(d)));
                    eat *= decay(lam * d);
                }
                _ => {
                    et = e.mul(cexp_step(cl.p.scale(tt - lo)));
                    eat = ea * decay_long(lam * (tt - lo));
                }
            }
            from = Some(tt);
            let (gc, sc) = cl.drive_and_slope(tt, eat, et);
            let (gc, sc) = (gc * dir, sc * dir);
            if gc > 0.0 {
                a = tt;
            } else {
                b = tt;
            }
            // Close enough: the Newton step `gc / sc` is the time error of
            // the reversal, `delta`, which costs at most (T / k_e) J |sc|
            // delta^2 of position (`settle`, docs/simulator.md, "Reversals"),
            // while `|p delta|` stays below 1e-3 (where the step measures the
            // error).
            if gc * gc <= settle * sc.abs() && p2 * (gc * gc) <= 1.0e-6 * (sc * sc) {
                break;
            }
            let mut next = tt - gc / sc;
            if !(next > a && next < b) {
                next = 0.5 * (a + b);
            }
            let d = next - tt;
            if p2 * d * d < 1.0e-12 {
                // Quadratic convergence: `next` is at rounding.
                et = et.mul(cexp_tiny(cl.p.scale(d)));
                eat *= decay(lam * d);
                tt = next;
                break;
            }
            if b - a <= 1.0e-13 * h {
                break;
            }
            tt = next;
        }
        (tt, et, eat)
    }

    /// [`SimulatedRig::substep`] with or without a contact force depending on
    /// the state, and with the quadratic or the exact branch.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn substep_any(
        &self,
        contact: bool,
        exact: bool,
        s: &PlantState,
        branch: &Branch,
        span: Span,
        u: f64,
        watch: Option<(f64, f64, f64)>,
    ) -> Result<Step, f64> {
        match (contact, exact) {
            (true, false) => self.substep::<true, false>(s, branch, span, u, watch),
            (false, false) => self.substep::<false, false>(s, branch, span, u, watch),
            (true, true) => self.substep::<true, true>(s, branch, span, u, watch),
            (false, true) => self.substep::<false, true>(s, branch, span, u, watch),
        }
    }

    /// Accepts a step (a Taylor step or a Runge-Kutta sub-step) of length `len`
    /// that ends at `t_end` in `next`: stores it and counts it; at a reversal
    /// (`reversal`, the branch ran the way `dir`) opens the new branch the other
    /// way (by the series' closed forms where `closed`, the exponential scheme) and counts the reversals of zero length (shorter than `h_min`) in a
    /// row.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn accept(
        &self,
        walk: &mut Walk<'_>,
        closed: bool,
        next: PlantState,
        t_end: f64,
        len: f64,
        reversal: bool,
        dir: f64,
        h_min: f64,
    ) -> Result<(), SimError> {
        if !next.is_finite() {
            return Err(SimError::NonFiniteState { time_s: t_end });
        }
        *walk.state = next;
        walk.t = t_end;
        walk.work.accepted += 1;
        if reversal {
            walk.work.reversals += 1;
            let p = &self.params.plant;
            let w = p.capacitance_f * next.voltage_v + p.transformer_ratio_n_per_v * next.x_m;
            let branch = if closed {
                self.duhem.branch_by_closed_series(next.v_h_v, w, -dir)
            } else {
                self.duhem.branch(next.v_h_v, w, -dir)
            };
            *walk.current = Some(branch?);
            walk.just_reversed = true;
            walk.zero_reversals = if len < h_min { walk.zero_reversals + 1 } else { 0 };
        } else {
            walk.just_reversed = false;
            walk.zero_reversals = 0;
        }
        Ok(())
    }

    /// Integrates over `[t0, t0 + length)` from `state` with the command `u`
    /// (after the DAC) held, in sub-steps of at most `Ts / simulator.substeps`,
    /// shortened where the error estimates ask for it, each ending at a
    /// reversal of the hysteresis or a jump of the prescribed force that falls
    /// inside it (docs/simulator.md).
    #[inline]
    fn integrate(
        &self,
        state: &mut PlantState,
        current: &mut Option<Branch>,
        work: &mut StepCount,
        t0: f64,
        length: f64,
        u: f64,
    ) -> Result<(), SimError> {
        // One copy of the loop per scheme: each has only its own steps' code
        // (the Taylor step's loop-invariant set-up, hoisted by the compiler,
        // otherwise runs at every call whatever the scheme).
        match self.params.simulator.scheme {
            Scheme::RungeKutta => self.integrate_scheme::<SCHEME_RUNGE_KUTTA>(state, current, work, t0, length, u),
            Scheme::Taylor => self.integrate_scheme::<SCHEME_TAYLOR>(state, current, work, t0, length, u),
            Scheme::Exponential => self.integrate_scheme::<SCHEME_EXPONENTIAL>(state, current, work, t0, length, u),
        }
    }

    /// [`SimulatedRig::integrate`] for the scheme `SCHEME` (one of
    /// `SCHEME_RUNGE_KUTTA`, `SCHEME_TAYLOR`, `SCHEME_EXPONENTIAL`).
    fn integrate_scheme<const SCHEME: u8>(
        &self,
        state: &mut PlantState,
        current: &mut Option<Branch>,
        work: &mut StepCount,
        t0: f64,
        length: f64,
        u: f64,
    ) -> Result<(), SimError> {
        let contact = self.force_override.is_none() && matches!(self.environment, ExternalForce::Contact { .. });
        // The exponential scheme's branches by the series' closed forms
        // (`Duhem::branch_by_closed_series`); the others' as before, bit for bit.
        let closed = SCHEME == SCHEME_EXPONENTIAL;
        let p = &self.params.plant;
        let (cap, tr) = (p.capacitance_f, p.transformer_ratio_n_per_v);
        let h_max = self.substep_s;
        let h_min = h_max * 1.0e-6;
        let end = t0 + length;
        let mut h = work.next_step_s.min(h_max);
        let mut walk = Walk { state, current, work, t: t0, just_reversed: false, zero_reversals: 0 };
        let mut exact = false;
        let mut taylor = SCHEME == SCHEME_TAYLOR
            && !contact
            && (self.force_override.is_some() || !matches!(self.environment, ExternalForce::Prescribed { .. }));
        // The closed form takes a held force, not a ramp.
        let mut exponential = SCHEME == SCHEME_EXPONENTIAL
            && !contact
            && match self.force_override {
                Some(f) => f.slope_n_per_s == 0.0,
                None => !matches!(self.environment, ExternalForce::Prescribed { .. }),
            };
        let mut steps = 0u32;
        loop {
            let t = walk.t;
            walk.work.next_step_s = h;
            let remaining = end - t;
            if remaining <= 1.0e-9 * h_max {
                return Ok(());
            }
            steps += 1;
            if steps > MAX_STEPS_PER_PERIOD {
                return Err(SimError::StepLimit { time_s: t });
            }
            let mut h_try = if remaining - h < 1.0e-3 * h_max { remaining } else { h };
            let (mut t_end, mut force_until) = (t + h_try, f64::INFINITY);
            if let Some(tj) = self.environment_jump(t, t + h_try) {
                (h_try, t_end, force_until) = (tj - t, tj, just_below(tj));
            }
            let s = *walk.state;
            // The direction of the hysteresis branch: the sign of the drive, or
            // the current one right after a reversal or while the drive is
            // exactly zero (at rest).
            let r0 = self.drive(s.voltage_v, s.v_m_per_s, u);
            let dir_now = walk.current.map_or(1.0, |b| b.sign());
            let dir = if walk.just_reversed || r0 == 0.0 {
                dir_now
            } else if r0 > 0.0 {
                1.0
            } else {
                -1.0
            };
            // The hysteresis branch: the current one while it runs that way and
            // the drive is near its start, else a new one from `s` (made in
            // place: a rejected sub-step would make the same one again).
            let w = cap * s.voltage_v + tr * s.x_m;
            // (A closed-form step linearises the branch about its own start;
            // right after a reversal the current one starts there.)
            if (exponential && !walk.just_reversed) || !matches!(walk.current, Some(b) if b.sign() == dir && b.near(w))
            {
                let branch = if closed {
                    self.duhem.branch_by_closed_series(s.v_h_v, w, dir)
                } else {
                    self.duhem.branch(s.v_h_v, w, dir)
                };
                *walk.current = Some(branch?);
            }
            let Some(branch) = walk.current.as_ref() else { return Err(SimError::NonFiniteState { time_s: t }) };
            // A Taylor step where it serves: no contact, no prescribed force of
            // the environment (a held or linear one is), the quadratic branch.
            if taylor {
                let force = self.force_override.map_or((0.0, 0.0), |f| (f.at(t), f.slope_n_per_s));
                let watch = (walk.zero_reversals < 2).then_some((r0, dir, self.drive_floor));
                if let Some((step, h_t, reversal)) = self.taylor_step(&s, branch, u, remaining, force, watch) {
                    if step.branch_err_m > STEP_TOLERANCE_M {
                        // The quadratic branch falls short: Runge-Kutta
                        // sub-steps with the exact one.
                        (taylor, exact) = (false, true);
                        walk.work.rejected += 1;
                        continue;
                    }
                    self.accept(&mut walk, closed, step.state, t + h_t, h_t, reversal, dir, h_min)?;
                    continue;
                }
            }
            if exponential {
                let force = self.force_override.map_or(0.0, |f| f.force_n);
                let watch = (walk.zero_reversals < 2).then_some((r0, dir, self.drive_floor));
                let just = walk.just_reversed;
                if let Some((step, h_e, reversal)) = self.exponential_step(&s, branch, u, remaining, force, watch, just)
                {
                    self.accept(&mut walk, closed, step.state, t + h_e, h_e, reversal, dir, h_min)?;
                    continue;
                }
                // The closed form does not serve: Runge-Kutta sub-steps with
                // the exact branch for the rest of the span.
                (exponential, exact) = (false, true);
                walk.work.rejected += 1;
                continue;
            }
            let r6 = |h: f64| {
                if (h - h_max).abs() <= 1.0e-12 * h_max {
                    self.r6
                } else {
                    decay(h * self.inv_tau / 6.0)
                }
            };
            let span = Span { t, h: h_try, r6: r6(h_try), force_until };
            // A reversal is located where the drive turns against the branch
            // by more than a negligible floor (at rest its sign is rounding),
            // except after two reversals of zero length in a row (a tangency:
            // the drive touches zero and goes on).
            let watch = (walk.zero_reversals < 2).then_some((r0, dir, self.drive_floor));
            let (step, reversal) = match self.substep_any(contact, exact, &s, branch, span, u, watch) {
                Ok(step) => (step, false),
                Err(theta) => {
                    // A reversal inside the sub-step: step to where the drive
                    // crosses zero, then go on from there on a new branch the
                    // other way (docs/simulator.md).
                    h_try *= theta.clamp(0.0, 1.0);
                    t_end = t + h_try;
                    let first = Span { t, h: h_try, r6: r6(h_try), force_until };
                    // (Without a watch the sub-step always ends.)
                    let step = self.substep_any(contact, exact, &s, branch, first, u, None);
                    (step.unwrap_or(Step { state: s, rk_err_m: 0.0, branch_err_m: 0.0 }), true)
                }
            };
            let rk_ratio = step.rk_err_m * (1.0 / EMBEDDED_TOLERANCE_M);
            let branch_ratio = step.branch_err_m * (1.0 / STEP_TOLERANCE_M);
            let err = rk_ratio.max(branch_ratio);
            if err > 1.0 && h_try > h_min {
                if branch_ratio > 1.0 && rk_ratio <= 1.0 && !exact {
                    // The quadratic branch is what falls short: the exact one.
                    exact = true;
                } else {
                    h = h_try * (0.9 * inv_fifth_root(err)).clamp(0.1, 0.9);
                }
                walk.work.rejected += 1;
                continue;
            }
            self.accept(&mut walk, closed, step.state, t_end, h_try, reversal, dir, h_min)?;
            if !reversal && h_try < h_max {
                // Longer again as far as the estimate allows.
                let grow = if err > 0.0 { 0.9 * inv_fifth_root(err) } else { 4.0 };
                h = (h_try * grow.clamp(1.0, 4.0)).max(h).min(h_max);
            }
        }
    }

    /// Advances one period as [`SimulatedRig::advance`], with the external force
    /// held at `force_n` instead of the environment's (for model-based estimators).
    ///
    /// # Errors
    /// As [`SimulatedRig::advance`].
    pub fn advance_with_force(&mut self, command_v: f64, force_n: f64) -> Result<(), SimError> {
        self.advance_with_force_ramp(command_v, force_n, force_n)
    }

    /// Advances one period as [`SimulatedRig::advance`], with the external force
    /// linear from `start_n` at the start of the period to `end_n` at its end,
    /// instead of the environment's (a force sampled once per period).
    ///
    /// # Errors
    /// A non-finite force ([`SimError::NonFiniteForce`]), else as [`SimulatedRig::advance`].
    pub fn advance_with_force_ramp(&mut self, command_v: f64, start_n: f64, end_n: f64) -> Result<(), SimError> {
        if !(start_n.is_finite() && end_n.is_finite()) {
            return Err(SimError::NonFiniteForce);
        }
        let slope_n_per_s = (end_n - start_n) / self.params.sample_time_s;
        self.force_override = Some(ForceRamp { time_s: self.time_s, force_n: start_n, slope_n_per_s });
        let r = self.advance(command_v);
        self.force_override = None;
        r
    }

    /// Advances one control period with the command `command_v` (before the DAC).
    ///
    /// The loop delay `delay_s` (`loop.delay_s`) splits the period into two spans
    /// with held commands: `[0, delay_s)` with the previous command still applied,
    /// then `[delay_s, Ts)` with the new one (a zero-order hold delayed by
    /// `delay_s`). With `delay_s = 0` the new command acts over the whole period.
    ///
    /// # Errors
    /// A non-finite command, an ill-posed hysteresis state ([`SimError::OutsideDomain`]
    /// on a rig with `a >= 2 b + C`, else [`SimError::Model`]), or a non-finite state;
    /// the rig is then left as it was before the period (state and time).
    pub fn advance(&mut self, command_v: f64) -> Result<(), SimError> {
        if !command_v.is_finite() {
            return Err(SimError::NonFiniteCommand);
        }
        let u = self.dac(command_v);
        let ts = self.params.sample_time_s;
        let delay = self.params.delay_s;
        let t0 = self.time_s;
        // Work on copies: a period either completes or leaves the rig as it was.
        let mut state = self.state;
        let mut current = self.branch;
        let mut work = StepCount { next_step_s: self.work.next_step_s, ..StepCount::default() };
        // `[0, delay)` under the previous command, `[delay, Ts)` under the new
        // one; with no delay, one span of the whole period.
        let mut r = Ok(());
        if delay > 0.0 {
            r = self.integrate(&mut state, &mut current, &mut work, t0, delay, self.command_v);
        }
        if r.is_ok() && delay < ts {
            r = self.integrate(&mut state, &mut current, &mut work, t0 + delay, ts - delay, u);
        }
        self.work = work;
        if let Err(SimError::Model(error @ DuhemError::IllPosed { .. })) = r {
            let p = &self.params.plant;
            let (a_f, limit_f) = (p.hysteresis.a_f, 2.0 * p.hysteresis.b_f + p.capacitance_f);
            if a_f >= limit_f {
                return Err(SimError::OutsideDomain { error, a_f, limit_f });
            }
        }
        r?;
        // At rest the ringing decays towards zero velocity: skip the subnormal
        // numbers, on which arithmetic is many times slower.
        if state.v_m_per_s.abs() < crate::filter::TINY {
            state.v_m_per_s = 0.0;
        }
        self.command_v = u;
        self.state = state;
        self.branch = current;
        self.time_s = t0 + ts;
        self.sequence = self.sequence.wrapping_add(1);
        Ok(())
    }

    fn noise(&mut self, rms: f64) -> f64 {
        if rms > 0.0 {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            rms * z
        } else {
            0.0
        }
    }

    /// Samples the sensors now (noise, saturation, quantisation).
    pub fn measure(&mut self) -> Measurement {
        let f = self.external_force_n();
        self.measure_with_force(f)
    }

    /// Samples the sensors now as [`SimulatedRig::measure`], the load cell
    /// reading `force_n` (the true external force when the caller gives it,
    /// see [`SimulatedRig::advance_with_force_ramp`]) instead of the environment's.
    pub fn measure_with_force(&mut self, force_n: f64) -> Measurement {
        let s = self.params.sensors;
        let a = self.params.amplifier;
        let x = self.state.x_m + self.noise(s.position.noise_rms_m);
        let f = force_n + self.noise(s.force.noise_rms_n);
        let v = self.state.voltage_v + self.noise(s.voltage.noise_rms_v);
        Measurement {
            sequence: self.sequence,
            position_m: quantise(x, s.position.range_m[0], s.position.range_m[1], s.position.adc_bits),
            force_n: quantise(f, s.force.range_n[0], s.force.range_n[1], s.force.adc_bits),
            voltage_v: quantise(v, a.voltage_min_v, a.voltage_max_v, s.voltage.adc_bits),
        }
    }
}

/// Where the rig's Duhem law (7) has a solution (`../shared/paper-notes.md`
/// note 10, docs/simulator.md "Where the model is well-posed"): for every
/// input only if `a < 2 b + C`; else on a domain of excitations, given here
/// by two measures from rest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HysteresisDomain {
    /// `a` of the rig (`plant.hysteresis.a_f`), in F.
    pub a_f: f64,
    /// `2 b + C` of the rig (`plant.hysteresis.b_f`, `plant.capacitance_f`), in F.
    pub limit_f: f64,
    /// `a < 2 b + C`: well-posed for every input.
    pub globally_well_posed: bool,
    /// The highest voltage a quasi-static sweep from rest may reach and still
    /// turn back (the coefficient of `v_h'` for the way back stays positive),
    /// from the branch in closed form; None when every voltage of the
    /// amplifier's range may.
    pub quasi_static_sweep_v: Option<f64>,
    /// The largest step from rest, within one period, that the simulated rig
    /// runs through well-posed, held for [`DOMAIN_HOLD_PERIODS`] periods and back
    /// to rest as long, to [`DOMAIN_STEP_RESOLUTION_V`] (bisection; the model
    /// itself has no solution beyond, paper-notes note 10); None when the
    /// amplifier's full range does.
    pub step_from_rest_v: Option<f64>,
}

/// Periods each level of [`HysteresisDomain::step_from_rest_v`]'s step is held.
pub const DOMAIN_HOLD_PERIODS: usize = 50;

/// Resolution of [`HysteresisDomain::step_from_rest_v`], in V.
pub const DOMAIN_STEP_RESOLUTION_V: f64 = 0.05;

/// Where the rig's hysteresis model is well-posed ([`HysteresisDomain`]):
/// about 30 short open-loop runs of the simulated rig when `a >= 2 b + C`.
///
/// # Errors
/// The first invalid rig parameter, by name.
pub fn hysteresis_domain(rig: &RigParams) -> Result<HysteresisDomain, ParamError> {
    rig.validate()?;
    let p = &rig.plant;
    let h = &p.hysteresis;
    let limit_f = 2.0 * h.b_f + p.capacitance_f;
    let globally_well_posed = h.a_f < limit_f;
    let a = &rig.amplifier;
    let v0 = a.voltage_min_v.max(0.0).min(a.voltage_max_v);
    let range_v = a.voltage_max_v - v0;
    if globally_well_posed {
        return Ok(HysteresisDomain {
            a_f: h.a_f,
            limit_f,
            globally_well_posed,
            quasi_static_sweep_v: None,
            step_from_rest_v: None,
        });
    }
    // Quasi-static, from rest at v0 (v_h = 0): along the rising branch the
    // coefficient is D(z) = beta - (beta - D0) exp(-alpha z), and the one for
    // the way back b + C - alpha e = 2 (b + C) - D(z); it reaches the
    // simulator's floor where D(z) = (2 - eps) (b + C).
    let (cap, tr, k) = (p.capacitance_f, p.transformer_ratio_n_per_v, p.stiffness_n_per_m);
    let g = tr * tr / k;
    let w0 = (cap + g) * v0;
    let beta = h.a_f + cap;
    let bc = h.b_f + cap;
    let d0 = bc - h.alpha_per_v * w0;
    let top = beta - (2.0 - crate::duhem::MIN_DENOMINATOR_FRACTION) * bc;
    let quasi_static_sweep_v = if d0 >= (2.0 - crate::duhem::MIN_DENOMINATOR_FRACTION) * bc {
        Some(v0)
    } else {
        let z = -libm::log(top / (beta - d0)) / h.alpha_per_v;
        let w = w0 + beta * z + (beta - d0) / h.alpha_per_v * (libm::exp(-h.alpha_per_v * z) - 1.0);
        let v = (w + g * z) / (cap + g);
        (v < a.voltage_max_v).then_some(v)
    };
    // Steps from rest: the largest that runs, by bisection.
    let runs = |step_v: f64| -> bool {
        let Ok(mut sim) = SimulatedRig::new(*rig, ExternalForce::None, 0) else { return false };
        (0..2 * DOMAIN_HOLD_PERIODS + 2).all(|i| {
            let u = if (2..DOMAIN_HOLD_PERIODS + 2).contains(&i) { v0 + step_v } else { v0 };
            sim.advance(u).is_ok()
        })
    };
    let step_from_rest_v = if runs(range_v) {
        None
    } else {
        let (mut lo, mut hi) = (0.0, range_v);
        while hi - lo > DOMAIN_STEP_RESOLUTION_V {
            let mid = 0.5 * (lo + hi);
            if runs(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Some(lo)
    };
    Ok(HysteresisDomain { a_f: h.a_f, limit_f, globally_well_posed, quasi_static_sweep_v, step_from_rest_v })
}

#[cfg(test)]
mod tests {
    use super::{
        decay, decay_long, hysteresis_domain, inv_fifth_root, poly, root_below, LOG2_TAYLOR_TOLERANCE, TAYLOR_ARRAY,
        TAYLOR_DEGREE, TAYLOR_TOLERANCE_M,
    };
    use crate::duhem::{Duhem, DuhemError, HysteresisEstimator};

    #[test]
    fn domain_of_the_reference_rig() {
        let cfg = crate::config::Config::default_config().expect("default");
        let rig = cfg.rig_params();
        let d = hysteresis_domain(&rig).expect("valid");
        assert!(!d.globally_well_posed && d.a_f > d.limit_f, "{d:?}");
        // docs/simulator.md: 0 -> 44 V in one period runs, 0 -> 150 V does not.
        let step = d.step_from_rest_v.expect("bounded");
        assert!(step > 44.0 && step < 150.0, "{d:?}");
        // The quasi-static bound against the estimator's own integration of (7)
        // (no step relaxation in the plant): a sweep 2 % below it turns back,
        // 2 % above it does not.
        let sweep = d.quasi_static_sweep_v.expect("bounded");
        let p = rig.plant;
        let m = Duhem {
            params: p.hysteresis,
            capacitance_f: p.capacitance_f,
            transformer_ratio_n_per_v: p.transformer_ratio_n_per_v,
        };
        let sweep_and_back = |top: f64| -> Result<f64, DuhemError> {
            let mut est = HysteresisEstimator::new(m);
            let n = 20_000;
            for i in 0..=n + 200 {
                let v = if i <= n { top * f64::from(i) / f64::from(n) } else { top - 0.01 * f64::from(i - n) };
                let x = p.transformer_ratio_n_per_v / p.stiffness_n_per_m * (v - est.v_h());
                est.update(v, x)?;
            }
            Ok(est.v_h())
        };
        assert!(sweep_and_back(0.98 * sweep).is_ok(), "{d:?}");
        assert!(matches!(sweep_and_back(1.02 * sweep), Err(DuhemError::IllPosed { .. })), "{d:?}");
        // A well-posed set has no bounds.
        let mut well = rig;
        well.plant.hysteresis.a_f = 0.9 * d.limit_f;
        let d = hysteresis_domain(&well).expect("valid");
        assert!(d.globally_well_posed && d.step_from_rest_v.is_none() && d.quasi_static_sweep_v.is_none());
    }

    #[test]
    fn decay_matches_exp() {
        for i in 0..=2000 {
            let x = 0.2 * f64::from(i) / 2000.0;
            let want = libm::exp(-x);
            assert!((decay(x) - want).abs() <= 4.0 * f64::EPSILON * want, "{x}: {} vs {want}", decay(x));
        }
    }

    #[test]
    fn long_decay_is_exp() {
        for i in 0..=8000 {
            let x = 4.0 * f64::from(i) / 8000.0;
            let want = libm::exp(-x);
            let got = decay_long(x);
            assert!((got - want).abs() <= 1.0e-14 * want, "{x}: {got} vs {want}");
        }
    }

    #[test]
    fn log2_of_the_taylor_tolerance() {
        assert!((LOG2_TAYLOR_TOLERANCE - libm::log2(TAYLOR_TOLERANCE_M)).abs() < 1e-12);
    }

    #[test]
    fn root_below_is_at_most_half_a_percent_below() {
        for n in [13.0, 14.0] {
            let mut x = 1.0e-299;
            while x < 1.0e299 {
                let want = libm::pow(TAYLOR_TOLERANCE_M / x, 1.0 / n);
                let got = root_below(LOG2_TAYLOR_TOLERANCE, x, n);
                assert!(got <= want && got >= 0.995 * want, "{x} {n}: {got} vs {want}");
                x *= 1.37;
            }
        }
        assert_eq!(root_below(LOG2_TAYLOR_TOLERANCE, 0.0, 14.0), f64::INFINITY);
    }

    #[test]
    fn estrin_matches_horner() {
        let mut c = [0.0; TAYLOR_ARRAY];
        for (n, v) in c.iter_mut().enumerate().take(TAYLOR_DEGREE + 1) {
            *v = libm::sin(1.0 + n as f64) / (1.0 + n as f64);
        }
        for i in 0..=100 {
            let th = 6.0 * f64::from(i) / 100.0 - 1.0;
            let want = (0..=TAYLOR_DEGREE).rev().fold(0.0, |acc, n| acc * th + c[n]);
            let scale: f64 = (0..=TAYLOR_DEGREE).map(|n| (c[n] * libm::pow(th.abs(), n as f64)).abs()).sum();
            assert!((poly(&c, th) - want).abs() <= 1e-14 * scale, "{th}");
        }
    }

    #[test]
    fn inv_fifth_root_matches_pow() {
        let mut x = 1.0e-30;
        while x < 1.0e30 {
            let want = libm::pow(x, -0.2);
            assert!((inv_fifth_root(x) - want).abs() <= 1e-5 * want, "{x}");
            x *= 1.37;
        }
    }
}

#[cfg(test)]
mod estimate_tests {
    use super::*;

    /// The embedded estimate of one sub-step against the sub-step's true error
    /// (16 sub-steps of a sixteenth on the same branch, the same ODE), at every
    /// period start of hard inputs, on the reference rig and a flexure stage.
    fn ratios(rig: RigParams, commands: &[f64]) -> Vec<(f64, f64)> {
        let mut sim = SimulatedRig::new(rig, ExternalForce::None, 0).expect("valid");
        let p = rig.plant;
        let (cap, tr) = (p.capacitance_f, p.transformer_ratio_n_per_v);
        let h_max = sim.substep_s;
        let mut out = Vec::new();
        for &c in commands {
            let s = sim.state;
            let u = sim.dac(c);
            let w = cap * s.voltage_v + tr * s.x_m;
            let r0 = sim.drive(s.voltage_v, s.v_m_per_s, u);
            let dir = if r0 >= 0.0 { 1.0 } else { -1.0 };
            if let Ok(branch) = sim.duhem.branch(s.v_h_v, w, dir) {
                for k in [1.0, 0.5, 0.25, 0.125] {
                    let h = h_max * k;
                    let span =
                        |t: f64, h: f64| Span { t, h, r6: decay(h * sim.inv_tau / 6.0), force_until: f64::INFINITY };
                    let Ok(coarse) = sim.substep::<false, false>(&s, &branch, span(sim.time_s, h), u, None) else {
                        continue;
                    };
                    let mut f = s;
                    for i in 0..16 {
                        let hi = h / 16.0;
                        let t = sim.time_s + f64::from(i) * hi;
                        f = sim.substep::<false, false>(&f, &branch, span(t, hi), u, None).expect("no watch").state;
                    }
                    let e = coarse.state;
                    let true_err = (e.x_m - f.x_m).abs().max((e.v_m_per_s - f.v_m_per_s).abs() * sim.inv_omega);
                    out.push((coarse.rk_err_m, true_err));
                }
            }
            if sim.advance(c).is_err() {
                break;
            }
        }
        out
    }

    #[test]
    fn embedded_estimate_against_the_true_step_error() {
        let cfg = crate::config::Config::default_config().expect("default");
        let reference = cfg.rig_params();
        let mut flexure = reference;
        flexure.plant.mass_kg = 0.1;
        flexure.plant.stiffness_n_per_m = 2e6;
        flexure.plant.damping_n_s_per_m = 45.0;
        flexure.plant.transformer_ratio_n_per_v = 1.33;
        flexure.plant.capacitance_f = 1e-5;
        flexure.plant.hysteresis.a_f = 1.5e-5;
        flexure.plant.hysteresis.b_f = 6e-6;
        flexure.plant.hysteresis.alpha_per_v = 0.01;
        flexure.amplifier.time_constant_s = 3e-5;
        flexure.sample_time_s = 50e-6;
        let mut cmds = vec![0.0; 5];
        cmds.extend([40.0; 30]);
        cmds.extend([10.0; 30]);
        cmds.extend([25.0; 30]);
        let mut seed = 7u64;
        for i in 0..300 {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let r = (seed >> 11) as f64 / (1u64 << 53) as f64;
            cmds.push(if i < 100 { 0.4 * f64::from(i) } else { 40.0 + 20.0 * (r - 0.5) });
        }
        let mut fcmds = vec![0.0; 5];
        fcmds.extend([150.0; 40]);
        fcmds.extend([-30.0; 40]);
        fcmds.extend([60.0; 20]);
        for _ in 0..100 {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let r = (seed >> 11) as f64 / (1u64 << 53) as f64;
            fcmds.push(-30.0 + 180.0 * r);
        }
        let mut light = reference;
        light.plant.mass_kg = 2e-3;
        light.plant.stiffness_n_per_m = 1e8;
        light.plant.damping_n_s_per_m = 45.0;
        light.plant.transformer_ratio_n_per_v = 12.0;
        light.plant.capacitance_f = 2e-6;
        light.plant.hysteresis.a_f = 3e-6;
        light.plant.hysteresis.b_f = 1e-6;
        light.plant.hysteresis.alpha_per_v = 0.02;
        light.amplifier.time_constant_s = 1e-5;
        light.sample_time_s = 40e-6;
        let scale = EMBEDDED_TOLERANCE_M / STEP_TOLERANCE_M;
        for (name, rig, c) in [("reference", reference, &cmds), ("flexure", flexure, &fcmds), ("light", light, &fcmds)]
        {
            let v = ratios(rig, c);
            assert!(v.len() > 400, "{name}: {} probes", v.len());
            // Where the estimate matters, it overestimates the step's error by
            // more than the factor between the two tolerances.
            let mut r: Vec<f64> =
                v.iter().filter(|(e, _)| *e > 0.1 * STEP_TOLERANCE_M).map(|(e, t)| e / t.max(1e-300)).collect();
            r.sort_by(f64::total_cmp);
            if let Some(&least) = r.first() {
                assert!(least >= scale, "{name}: estimate only {least:.3e} x the true error");
            }
            // What is accepted has a true error within the step tolerance.
            let accepted_true = v.iter().filter(|(e, _)| *e <= EMBEDDED_TOLERANCE_M).map(|p| p.1).fold(0.0, f64::max);
            assert!(accepted_true <= STEP_TOLERANCE_M, "{name}: {accepted_true:.3e} m");
            println!(
                "{name}: {} probes, {} with estimate > 0.1 STEP_TOLERANCE_M; estimate / true error there: min {:.3e}, \
                 median {:.3e}; largest true error where the estimate <= EMBEDDED_TOLERANCE_M: {accepted_true:.3e} m",
                v.len(),
                r.len(),
                r.first().copied().unwrap_or(f64::NAN),
                r.get(r.len() / 2).copied().unwrap_or(f64::NAN),
            );
        }
    }
}
