//! Discrete-time analysis of the sampled loops (paper-notes items 3 and 4):
//! closed-loop poles and stability margins for given gains, rig and filter.
//!
//! All blocks are linear and exact in z (zero-order hold):
//!
//! * `G_N(z)`: nominal mechanics, held voltage to position (the observer's model);
//! * `F(z)`, `A(z)`: the rig's amplifier and mechanics, held command to position
//!   and to the sampled amplifier voltage;
//! * `H(z) = K_u (D + (1 - 1/z)/Ts) / (1 - 1/z) * (V(z) + C)`: the law (14) on
//!   `sigma = V e + C e`, with `V(z)` the velocity estimator.
//!
//! The observer predicts the position from the commands through the nominal
//! mechanics and the amplifier, `x_hat = P w - G_N u_c` (see [`crate::observer`]).
//! With `u_c = H (x_hat - x)`, the position law `v_ctr = H_c (x_ref - x)` and the
//! command `w = v_ctr + Q u_c` (`Q` the compensation path: the Q-filter of the
//! mode and the lead on its slope), the closed loop's characteristic equation is
//!
//! ```text
//! (1 + H_c F)(1 + H G_N) - Q H (P - F) = 0
//! ```
//!
//! which splits into the two separate loops when the nominal model matches the
//! rig. The hysteresis enters as a disturbance and does not change stability.
//! The coupled loops' poles are computed as the eigenvalues of the blocks'
//! state-space interconnection (each block in its own low-order realisation),
//! not as the roots of this expanded polynomial: for a slow mode sampled fast its
//! roots cluster near `z = 1` and are ill-conditioned.
//!
//! A loop delay `delay` (`loop.delay_s`, up to one period) enters `F`, `A` and
//! `P` as a zero-order hold with a fractional input delay: over each period the
//! previous command acts for `delay`, the new one for the rest, and the previous
//! command is an extra state (`F(z) = (z n(z) + n_d(z)) / (z d(z))`, see
//! [`AmplifiedMechanics::zoh_delayed`]). The observer's own loop `1 + H G_N` has
//! no delay: `u_c` never leaves the kernel.

use nalgebra::{Complex, SMatrix, Schur};

use crate::discrete::{AmplifiedMechanics, Mechanics};
use crate::filter::LowPass;
use crate::kernel::Mode;
use crate::params::{FilterParams, KernelParams, PlantParams, SmcGains};
use crate::pid::PidParams;

/// `|z|`.
fn modulus(z: Complex<f64>) -> f64 {
    libm::hypot(z.re, z.im)
}

/// Largest polynomial degree and number of states handled (the compensated
/// position loop with a loop delay has degree 16; with `[observer_model]` and a
/// loop delay its interconnection has 27 states).
const N: usize = 28;

/// A polynomial in z, ascending powers, fixed capacity.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Poly {
    c: [f64; N + 1],
}

impl Poly {
    fn from_asc(coeffs: &[f64]) -> Self {
        let mut c = [0.0; N + 1];
        for (d, s) in c.iter_mut().zip(coeffs) {
            *d = *s;
        }
        Self { c }
    }

    fn from_desc(coeffs: &[f64]) -> Self {
        let mut c = [0.0; N + 1];
        let n = coeffs.len();
        for (i, v) in coeffs.iter().enumerate() {
            if let Some(slot) = c.get_mut(n - 1 - i) {
                *slot = *v;
            }
        }
        Self { c }
    }

    fn one() -> Self {
        Self::from_asc(&[1.0])
    }

    fn mul(&self, o: &Poly) -> Poly {
        let mut c = [0.0; N + 1];
        for (i, a) in self.c.iter().enumerate() {
            if *a == 0.0 {
                continue;
            }
            for (j, b) in o.c.iter().enumerate() {
                if let Some(slot) = c.get_mut(i + j) {
                    *slot += a * b;
                }
            }
        }
        Poly { c }
    }

    /// The product, or `None` if its degree exceeds the capacity.
    fn checked_mul(&self, o: &Poly) -> Option<Poly> {
        (self.degree() + o.degree() <= N).then(|| self.mul(o))
    }

    fn add(&self, o: &Poly) -> Poly {
        let mut c = self.c;
        for (d, s) in c.iter_mut().zip(o.c.iter()) {
            *d += s;
        }
        Poly { c }
    }

    fn sub(&self, o: &Poly) -> Poly {
        self.add(&o.scale(-1.0))
    }

    fn scale(&self, k: f64) -> Poly {
        let mut c = self.c;
        for v in c.iter_mut() {
            *v *= k;
        }
        Poly { c }
    }

    fn degree(&self) -> usize {
        let max = self.c.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let tol = max * 1e-14;
        self.c.iter().rposition(|v| v.abs() > tol).unwrap_or(0)
    }

    /// Horner's rule from the highest coefficient that is not exactly zero: the
    /// zeros above it (most of the fixed capacity) would leave the accumulator at
    /// zero, so skipping them gives the same value at a fraction of the cost
    /// (the loop analysis evaluates its return ratios on a grid of 4001 points).
    fn eval(&self, z: Complex<f64>) -> Complex<f64> {
        match self.c.iter().rposition(|v| *v != 0.0) {
            Some(top) => self.c[..top].iter().rev().fold(Complex::new(self.c[top], 0.0), |acc, a| acc * z + *a),
            None => Complex::new(0.0, 0.0),
        }
    }

    /// The roots, by the eigenvalues of the companion matrix; `None` when a
    /// coefficient is not finite or the eigenvalue iteration does not converge
    /// within its bound ([`MAX_SCHUR_ITERATIONS`]).
    fn roots(&self, out: &mut [Complex<f64>; N]) -> Option<usize> {
        if self.c.iter().any(|c| !c.is_finite()) {
            return None;
        }
        let n = self.degree();
        if n == 0 {
            return Some(0);
        }
        let lead = self.c[n];
        // Companion of the monic polynomial in the block [0..n), padded with zeros.
        let mut sub = SMatrix::<f64, N, N>::zeros();
        for i in 1..n {
            sub[(i, i - 1)] = 1.0;
        }
        for k in 0..n {
            let v = -self.c[k] / lead;
            if !v.is_finite() {
                return None;
            }
            sub[(k, n - 1)] = v;
        }
        // `sub` has N - n extra zero eigenvalues (its padding); keep the n of
        // largest modulus. A polynomial with zero roots keeps them as zeros too.
        largest_eigenvalues(sub, n, out)
    }
}

/// The `n` eigenvalues of largest modulus of `m` (the rest of its N are the zeros
/// of its padding), largest first, into `out`; `None` when the Schur iteration
/// does not converge within [`MAX_SCHUR_ITERATIONS`] or an eigenvalue is not finite.
fn largest_eigenvalues(m: SMatrix<f64, N, N>, n: usize, out: &mut [Complex<f64>; N]) -> Option<usize> {
    // The deflation test at machine precision can stall on the zero padding
    // next to the repeated poles of a large interconnection (the stiffened
    // observer's, 21 states and more); retried at 1e-12.
    let schur = Schur::try_new(m, f64::EPSILON, MAX_SCHUR_ITERATIONS)
        .or_else(|| Schur::try_new(m, SCHUR_RETRY_EPS, MAX_SCHUR_ITERATIONS))?;
    let ev = schur.complex_eigenvalues();
    let mut all = [Complex::new(0.0, 0.0); N];
    for (d, v) in all.iter_mut().zip(ev.iter()) {
        *d = *v;
        if !(d.re.is_finite() && d.im.is_finite()) {
            return None;
        }
    }
    // Insertion sort by descending modulus (no_std: no slice::sort_by on arrays of this type).
    for i in 1..N {
        let mut j = i;
        while j > 0 && modulus(all[j - 1]) < modulus(all[j]) {
            all.swap(j - 1, j);
            j -= 1;
        }
    }
    for (d, v) in out.iter_mut().zip(all.iter()).take(n) {
        *d = *v;
    }
    Some(n)
}

/// The bound on the Schur (QR) iterations of one eigenvalue problem: LAPACK
/// allows 30 per eigenvalue; this is 30 per row of the 16 x 16 companion matrix.
const MAX_SCHUR_ITERATIONS: usize = 30 * N;

/// The looser convergence threshold of the retried Schur iteration.
const SCHUR_RETRY_EPS: f64 = 1.0e-12;

/// A rational transfer function in z.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Tf {
    num: Poly,
    den: Poly,
}

impl Tf {
    fn series(&self, o: &Tf) -> Tf {
        Tf { num: self.num.mul(&o.num), den: self.den.mul(&o.den) }
    }

    fn eval(&self, z: Complex<f64>) -> Complex<f64> {
        self.num.eval(z) / self.den.eval(z)
    }
}

/// `K_u (D + (1 - 1/z)/Ts)/(1 - 1/z) * (V(z) + C)` for velocity-filter gain `g`.
fn law(g: &SmcGains, ts: f64, filter_gain: f64) -> Tf {
    let k = g.k_u;
    let a = 1.0 - filter_gain;
    let increment = Tf { num: Poly::from_asc(&[-k, k * (g.d * ts + 1.0)]), den: Poly::from_asc(&[-ts, ts]) };
    let sliding = Tf {
        num: Poly::from_asc(&[-filter_gain - g.c * ts * a, filter_gain + g.c * ts]),
        den: Poly::from_asc(&[-ts * a, ts]),
    };
    increment.series(&sliding)
}

/// The compensation path from `u_c` to the command: the Q-filter
/// `Q = g z / (z - (1 - g))` at `cutoff_hz`, followed by the lead
/// `1 + lead V_l(z)`, `V_l` the slope estimator at `compensation_lead_cutoff_hz`
/// (as [`crate::filter::VelocityEstimator`]).
fn compensation_tf(cutoff_hz: f64, filter: &FilterParams, ts: f64) -> Tf {
    let gq = LowPass::gain_for(cutoff_hz, ts);
    let q = Tf { num: Poly::from_asc(&[0.0, gq]), den: Poly::from_asc(&[gq - 1.0, 1.0]) };
    let gl = LowPass::gain_for(filter.compensation_lead_cutoff_hz, ts);
    let l = filter.compensation_lead_s;
    // 1 + l gl (z - 1) / (Ts (z - (1 - gl))) = (Ts (z - (1 - gl)) + l gl (z - 1)) / (Ts (z - (1 - gl)))
    let lead = Tf {
        num: Poly::from_asc(&[-ts * (1.0 - gl) - l * gl, ts + l * gl]),
        den: Poly::from_asc(&[-ts * (1.0 - gl), ts]),
    };
    q.series(&lead)
}

fn nominal_tf(p: &PlantParams, ts: f64) -> Tf {
    let (num, den) = Mechanics::zoh(p, ts).position_tf();
    Tf { num: Poly::from_desc(&num), den: Poly::from_desc(&den) }
}

/// The PID with its notches, `C(z) = kp + ki Ts z/(z - 1) + kd V(z)` times the
/// biquads, `V` the filtered difference at `derivative_cutoff_hz`.
fn pid_tf(p: &PidParams, ts: f64) -> Tf {
    let g = LowPass::gain_for(p.derivative_cutoff_hz, ts);
    let a = 1.0 - g;
    let zm1_zma = Poly::from_asc(&[a, -(1.0 + a), 1.0]);
    let z_zma = Poly::from_asc(&[0.0, -a, 1.0]);
    let zm1_sq = Poly::from_asc(&[1.0, -2.0, 1.0]);
    let num = zm1_zma
        .scale(p.kp_v_per_m * ts)
        .add(&z_zma.scale(p.ki_v_per_m_s * ts * ts))
        .add(&zm1_sq.scale(p.kd_v_s_per_m * g));
    let mut c = Tf { num, den: zm1_zma.scale(ts) };
    for n in p.notches() {
        let (b, a) = n.coefficients(ts);
        c = c.series(&Tf { num: Poly::from_asc(&[b[2], b[1], b[0]]), den: Poly::from_asc(&[a[2], a[1], a[0]]) });
    }
    c
}

/// The observer's prediction from the commands through the model `model` and
/// the amplifier `A = an / ad` (pole `e`):
/// `P(z) = c (zI - phi)^-1 (phi_v A(z) + gamma_cmd + gamma_delayed / z)`.
fn prediction_tf(model: &PlantParams, tau: f64, ts: f64, delay: f64, an: &Poly, ad: &Poly, e: f64) -> Tf {
    let gn = nominal_tf(model, ts);
    let nom = AmplifiedMechanics::zoh_delayed(model, tau, ts, delay);
    let phi_v = nalgebra::Vector2::new(nom.phi[(0, 2)], nom.phi[(1, 2)]);
    let gamma_cmd = nalgebra::Vector2::new(nom.gamma[0], nom.gamma[1]);
    let nv = Poly::from_desc(&nom.mechanical_numerator(&phi_v));
    let nc = Poly::from_desc(&nom.mechanical_numerator(&gamma_cmd));
    if nom.is_delayed() {
        // phi_v A + (gamma_cmd z + gamma_delayed) / z over the common denominator
        // z (z - e) = ad.
        let gamma_delayed = nalgebra::Vector2::new(nom.gamma_delayed[0], nom.gamma_delayed[1]);
        let nd = Poly::from_desc(&nom.mechanical_numerator(&gamma_delayed));
        let z = Poly::from_asc(&[0.0, 1.0]);
        let commands = z.mul(&nc).add(&nd).mul(&Poly::from_asc(&[-e, 1.0]));
        Tf { num: nv.mul(an).add(&commands), den: gn.den.mul(ad) }
    } else {
        Tf { num: nv.mul(an).add(&nc.mul(ad)), den: gn.den.mul(ad) }
    }
}

/// The blocks of the sampled loops for a kernel on a rig (see the module doc).
struct Blocks {
    /// The observer's law `H`.
    h: Tf,
    /// The position law `H_c`.
    hc: Tf,
    /// The nominal mechanics `G_N`.
    gn: Tf,
    /// The rig, command to position `F`.
    f: Tf,
    /// The observer's prediction from the commands `P`.
    p: Tf,
    /// The compensation path in open loop and force mode.
    q_open: Tf,
    /// The compensation path in position mode.
    q_pos: Tf,
    /// The PID baseline, when configured.
    pid: Option<Tf>,
    /// The stiffened observer (`[observer_model]`), when configured.
    stiffened: Option<Stiffened>,
}

/// The blocks of the stiffened observer of `[observer_model]` (see
/// [`crate::params::ObserverModelParams`]): the nominal observer's `u_N`,
/// low-passed by the blend `B`, is the prior `pi = B u_N`; the stiffened model
/// `x_S = P_S w - G_S (u'' + (pi - E w) / ratio)` with `E = voltage A + position F`
/// (the prior rewritten for the stiffened model through the measured `v = A w`
/// and `x = F w`), its law `u'' = H_S (x_S - x)`, and `u_c = pi + ratio u''`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Stiffened {
    /// The blend's low-pass `B`.
    blend: Tf,
    /// The stiffened observer's law `H_S`.
    h: Tf,
    /// The stiffened mechanics `G_S`.
    g: Tf,
    /// The stiffened observer's prediction from the commands `P_S`.
    p: Tf,
    /// The rig's amplifier `A`, command to the sampled voltage.
    amplifier: Tf,
    /// `T'/T`.
    ratio: f64,
    /// `C/den`.
    voltage: f64,
    /// `T/den`.
    position: f64,
    /// The rig's mechanics' denominator: `F`'s is it times `A`'s.
    mech_den: Poly,
}

impl Blocks {
    fn new(kernel: &KernelParams, plant: &PlantParams) -> Self {
        let ts = kernel.sample_time_s;
        let fg = LowPass::gain_for(kernel.filter.velocity_cutoff_hz, ts);
        let h = law(&kernel.observer, ts, fg);
        let hc = law(&kernel.controller, ts, fg);
        let gn = nominal_tf(&kernel.nominal, ts);
        let tau = kernel.amplifier.time_constant_s;
        let delay = kernel.delay_s.clamp(0.0, ts);
        let am = AmplifiedMechanics::zoh_delayed(plant, tau, ts, delay);
        let f = if am.is_delayed() {
            let (fnum, fden) = am.delayed_position_tf();
            Tf { num: Poly::from_desc(&fnum), den: Poly::from_desc(&fden) }
        } else {
            let (fnum, fden) = am.position_tf();
            Tf { num: Poly::from_desc(&fnum), den: Poly::from_desc(&fden) }
        };
        // The amplifier: v(k) = e v(k-1) + (1 - e) v_cmd(k-1), A(z) = (1 - e) / (z - e);
        // with the delay, v(k) = e v(k-1) + b0 v_cmd(k-1) + b1 v_cmd(k-2),
        // A(z) = (b0 z + b1) / (z (z - e)), b0 = 1 - e_l, b1 = e_l - e, e_l = exp(-(Ts - delay)/tau).
        let e = libm::exp(-ts / tau);
        let (an, ad) = if am.is_delayed() {
            let e_late = libm::exp(-(ts - delay) / tau);
            (Poly::from_asc(&[e_late - e, 1.0 - e_late]), Poly::from_asc(&[0.0, -e, 1.0]))
        } else {
            (Poly::from_asc(&[1.0 - e]), Poly::from_asc(&[-e, 1.0]))
        };
        let p = prediction_tf(&kernel.nominal, tau, ts, delay, &an, &ad, e);
        // The compensation's Q-filter on u_c, one cut-off per mode, with its lead.
        let q_open = compensation_tf(kernel.filter.compensation_cutoff_hz, &kernel.filter, ts);
        let q_pos = compensation_tf(kernel.filter.position_compensation_cutoff_hz, &kernel.filter, ts);
        let pid = kernel.pid.as_ref().map(|c| pid_tf(c, ts));
        let stiffened = kernel.observer_model.map(|m| {
            let model = m.stiffened(&kernel.nominal);
            let den = m.small_signal_den_f;
            let t = kernel.nominal.transformer_ratio_n_per_v;
            let gb = LowPass::gain_for(m.blend_cutoff_hz, ts);
            Stiffened {
                blend: Tf { num: Poly::from_asc(&[0.0, gb]), den: Poly::from_asc(&[gb - 1.0, 1.0]) },
                h: law(&m.gains(), ts, fg),
                g: nominal_tf(&model, ts),
                p: prediction_tf(&model, tau, ts, delay, &an, &ad, e),
                amplifier: Tf { num: an, den: ad },
                ratio: model.transformer_ratio_n_per_v / t,
                voltage: kernel.nominal.capacitance_f / den,
                position: t / den,
                mech_den: Poly::from_desc(&Mechanics::zoh(plant, ts).position_tf().1),
            }
        });
        Self { h, hc, gn, f, p, q_open, q_pos, pid, stiffened }
    }

    /// `M(z)`, the observer's `u_c` per unit of the command `w` (the loop broken
    /// at the command, the position measured through the rig): without
    /// `[observer_model]`, `M = H (P - F) / (1 + H G_N)`; with it,
    /// `M = (B M_N + H_S (ratio (P_S - F) + G_S E)) / (1 + H_S G_S)`, `M_N` the
    /// former and `E = voltage A + position F`.
    fn observer_gain(&self, z: Complex<f64>) -> Complex<f64> {
        let one = Complex::new(1.0, 0.0);
        let f = self.f.eval(z);
        let m_n = self.h.eval(z) * (self.p.eval(z) - f) / (one + self.h.eval(z) * self.gn.eval(z));
        match &self.stiffened {
            None => m_n,
            Some(s) => {
                let (hs, gs) = (s.h.eval(z), s.g.eval(z));
                let e = s.voltage * s.amplifier.eval(z) + s.position * f;
                (s.blend.eval(z) * m_n + hs * (s.ratio * (s.p.eval(z) - f) + gs * e)) / (one + hs * gs)
            }
        }
    }

    /// The compensated loop's return ratio at the command, `L = H_c F - Q M`
    /// (`H_c` absent in open loop), at `z`.
    fn compensated_return_ratio_at(&self, position: bool, z: Complex<f64>) -> Complex<f64> {
        let q = if position { &self.q_pos } else { &self.q_open };
        let first = if position { self.hc.eval(z) * self.f.eval(z) } else { Complex::new(0.0, 0.0) };
        first - q.eval(z) * self.observer_gain(z)
    }

    /// The closed loop from a correction of the position reference's value to
    /// the position, at `z`, in `mode`; `k_ff` is the feed-forward's static gain
    /// on the value (`k_N / T_N`, or 0 without feed-forward).
    fn reference_to_position(
        &self,
        mode: Mode,
        compensation: bool,
        k_ff: f64,
        z: Complex<f64>,
    ) -> Option<Complex<f64>> {
        let one = Complex::new(1.0, 0.0);
        let f = self.f.eval(z);
        match (mode, compensation) {
            (Mode::PositionPid, false) => {
                let c = self.pid.as_ref()?.eval(z);
                Some(f * (c + k_ff) / (one + c * f))
            }
            (Mode::Position, false) => {
                let c = self.hc.eval(z);
                Some(f * (c + k_ff) / (one + c * f))
            }
            (Mode::Position, true) => {
                let c = self.hc.eval(z);
                Some(f * (c + k_ff) / (one + self.compensated_return_ratio_at(true, z)))
            }
            _ => None,
        }
    }
}

/// Whether the learned feed-forward converges on one plant: the largest
/// `|Q(e^jw) (1 - L e^{jw lead} G(e^jw))|` over frequency and where it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearningReport {
    /// `sup_w |Q (1 - L e^{jw lead} G)|`; below 1 means the learning converges.
    pub convergence_factor: f64,
    /// The frequency of that supremum, in Hz.
    pub worst_frequency_hz: f64,
}

impl LearningReport {
    /// Whether the learning converges (factor below 1).
    pub fn converges(&self) -> bool {
        self.convergence_factor < 1.0
    }
}

/// The convergence of the learned feed-forward ([`crate::learning`]) of `kernel`
/// in `mode` (with or without compensation and the position feed-forward), on
/// the rig `plant` and on its small-signal plant: `G` is the closed loop from the
/// learned correction of the reference to the position, with the position law's
/// gains of `[learning.controller]` when configured. `None` without
/// `[learning]`, or for a mode without a position loop.
pub fn learning_convergence(
    kernel: &KernelParams,
    plant: &PlantParams,
    mode: Mode,
    compensation: bool,
    feedforward: bool,
) -> Option<[LearningReport; 2]> {
    let l = kernel.learning.as_ref()?;
    let kernel = &learning_kernel(kernel);
    let ts = kernel.sample_time_s;
    let (taps, m) = crate::learning::q_taps(l.q_cutoff_hz, ts);
    let k_ff =
        if feedforward { kernel.nominal.stiffness_n_per_m / kernel.nominal.transformer_ratio_n_per_v } else { 0.0 };
    // The rig and its small-signal plant on one frequency grid: Q and the lead
    // (most of the cost, a cosine per tap) do not depend on the plant.
    let blocks = [Blocks::new(kernel, plant), Blocks::new(kernel, &small_signal_plant(plant))];
    let mut worst = [LearningReport { convergence_factor: 0.0, worst_frequency_hz: 0.0 }; 2];
    let steps = 8192;
    for i in 1..=steps {
        let w = core::f64::consts::PI * i as f64 / steps as f64;
        let z = Complex::new(libm::cos(w), libm::sin(w));
        let q = taps
            .iter()
            .enumerate()
            .take(m + 1)
            .fold(0.0, |acc, (k, t)| acc + if k == 0 { *t } else { 2.0 * t * libm::cos(k as f64 * w) });
        let lead = Complex::new(libm::cos(w * f64::from(l.lead_periods)), libm::sin(w * f64::from(l.lead_periods)));
        for (b, worst) in blocks.iter().zip(worst.iter_mut()) {
            let g = b.reference_to_position(mode, compensation, k_ff, z)?;
            let factor = libm::fabs(q) * modulus(Complex::new(1.0, 0.0) - lead * g * l.gain);
            if !(factor <= worst.convergence_factor) {
                *worst = LearningReport {
                    convergence_factor: factor,
                    worst_frequency_hz: w / (2.0 * core::f64::consts::PI * ts),
                };
            }
        }
    }
    Some(worst)
}

/// The kernel's parameters as the learned feed-forward runs them: the position
/// law with `[learning.controller]`'s gains when configured.
fn learning_kernel(kernel: &KernelParams) -> KernelParams {
    match kernel.learning.and_then(|l| l.controller) {
        Some(controller) => KernelParams { controller, ..*kernel },
        None => *kernel,
    }
}

/// The closed loop `G` from a correction of the position reference to the
/// position (what the learned feed-forward learns through, see
/// [`learning_convergence`]) of `kernel` in `mode` on `plant`, at each of
/// `frequencies_hz`, written to `out` (the first `min` of both lengths).
/// The position law has `[learning.controller]`'s gains when configured, as in
/// [`learning_convergence`].
/// `None` for a mode without a position loop (or `position_pid` without `[pid]`).
pub fn reference_to_position_response(
    kernel: &KernelParams,
    plant: &PlantParams,
    mode: Mode,
    compensation: bool,
    feedforward: bool,
    frequencies_hz: &[f64],
    out: &mut [Complex<f64>],
) -> Option<()> {
    let kernel = &learning_kernel(kernel);
    let ts = kernel.sample_time_s;
    let k_ff =
        if feedforward { kernel.nominal.stiffness_n_per_m / kernel.nominal.transformer_ratio_n_per_v } else { 0.0 };
    let b = Blocks::new(kernel, plant);
    for (f, o) in frequencies_hz.iter().zip(out.iter_mut()) {
        let w = 2.0 * core::f64::consts::PI * f * ts;
        *o = b.reference_to_position(mode, compensation, k_ff, Complex::new(libm::cos(w), libm::sin(w)))?;
    }
    Some(())
}

/// Stability of one loop, or of the whole closed loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopReport {
    /// Closed-loop poles (only the first `pole_count` are set).
    pub poles: [Complex<f64>; N],
    /// Number of poles.
    pub pole_count: usize,
    /// Largest pole modulus; below 1 means stable.
    pub spectral_radius: f64,
    /// Smallest `|1 + L|` over frequency (the modulus margin), `L` the loop's
    /// return ratio (see [`Analysis`] for where each loop is broken); `NaN` if
    /// the loop has none.
    pub modulus_margin: f64,
    /// Gain margin as a factor (`inf` when the phase never crosses -180 deg);
    /// `NaN` without a return ratio.
    pub gain_margin: f64,
    /// Phase margin in degrees: the smallest angle between `L` and -1 at the
    /// gain crossovers `|L| = 1`, `180 - |arg L|` (`inf` when `|L|` never
    /// crosses 1; `NaN` without a return ratio).
    pub phase_margin_deg: f64,
    /// The lowest gain crossover frequency (`|L|` falls through 1) in Hz (`NaN` if none).
    pub crossover_hz: f64,
    /// The closed-loop bandwidth in Hz: the lowest frequency where the
    /// complementary sensitivity `|L / (1 + L)|` falls below `1/sqrt(2)` (-3 dB)
    /// (`NaN` if it never starts above it, or never falls).
    pub bandwidth_hz: f64,
    /// The sensitivity peak `max |1 / (1 + L)|` (the inverse of the modulus margin).
    pub sensitivity_peak: f64,
    /// Where the sensitivity peaks, in Hz.
    pub sensitivity_peak_hz: f64,
    /// The return ratio `L(z)`, where the loop has one.
    open_loop: Option<Tf>,
    /// The sample time of `L` in s.
    sample_time_s: f64,
}

impl LoopReport {
    /// Whether all poles lie inside the unit circle.
    pub fn is_stable(&self) -> bool {
        self.spectral_radius < 1.0 - 1e-9
    }

    /// The poles as a slice.
    pub fn poles(&self) -> &[Complex<f64>] {
        &self.poles[..self.pole_count]
    }

    /// The return ratio `L(e^{j 2 pi f Ts})` at `frequency_hz` (`None` if the
    /// loop has none: see [`Analysis`] for where each loop is broken).
    pub fn open_loop_response(&self, frequency_hz: f64) -> Option<Complex<f64>> {
        let l = self.open_loop.as_ref()?;
        let w = 2.0 * core::f64::consts::PI * frequency_hz * self.sample_time_s;
        Some(l.eval(Complex::new(libm::cos(w), libm::sin(w))))
    }

    /// The return ratio as a discrete transfer function: numerator and
    /// denominator coefficients in descending powers of `z` (the convention of
    /// python-control's `TransferFunction(num, den, dt)` and SciPy's `dlti`),
    /// each `N + 1` long with leading zeros; `None` if the loop has none.
    pub fn open_loop_coefficients(&self) -> Option<([f64; N + 1], [f64; N + 1])> {
        let l = self.open_loop.as_ref()?;
        let desc = |p: &Poly| {
            let mut c = p.c;
            c.reverse();
            c
        };
        Some((desc(&l.num), desc(&l.den)))
    }

    /// The slowest closed-loop time constant in s (from the largest pole).
    pub fn slowest_time_constant_s(&self, sample_time_s: f64) -> f64 {
        if self.spectral_radius <= 0.0 {
            0.0
        } else {
            -sample_time_s / libm::log(self.spectral_radius)
        }
    }
}

/// A placeholder for a loop that is not configured (never reported).
const EMPTY_REPORT: LoopReport = LoopReport {
    poles: [Complex::new(0.0, 0.0); N],
    pole_count: 0,
    spectral_radius: 0.0,
    modulus_margin: f64::NAN,
    gain_margin: f64::NAN,
    phase_margin_deg: f64::NAN,
    crossover_hz: f64::NAN,
    bandwidth_hz: f64::NAN,
    sensitivity_peak: f64::NAN,
    sensitivity_peak_hz: f64::NAN,
    open_loop: None,
    sample_time_s: 0.0,
};

fn report(char_poly: &Poly, open_loop: Option<&Tf>, grid: &Grid) -> LoopReport {
    let mut poles = [Complex::new(0.0, 0.0); N];
    let n = char_poly.roots(&mut poles);
    report_with_poles(poles, n, open_loop, grid)
}

/// The report of a loop whose closed-loop poles are the first `n` of `poles`
/// (`None`: not computable).
fn report_with_poles(poles: [Complex<f64>; N], n: Option<usize>, open_loop: Option<&Tf>, grid: &Grid) -> LoopReport {
    let ts = grid.sample_time_s;
    // Everything NaN until computed: NaN is neither stable nor unstable.
    let mut r = LoopReport {
        poles,
        pole_count: 0,
        spectral_radius: f64::NAN,
        modulus_margin: f64::NAN,
        gain_margin: f64::NAN,
        phase_margin_deg: f64::NAN,
        crossover_hz: f64::NAN,
        bandwidth_hz: f64::NAN,
        sensitivity_peak: f64::NAN,
        sensitivity_peak_hz: f64::NAN,
        open_loop: open_loop.copied(),
        sample_time_s: ts,
    };
    let Some(n) = n else {
        return r; // the poles are not computable
    };
    r.pole_count = n;
    r.spectral_radius = r.poles[..n].iter().fold(0.0f64, |m, p| m.max(modulus(*p)));
    if let Some(l) = open_loop {
        margins(&mut r, &|z| l.eval(z), grid);
    }
    r
}

/// Intervals of the margins' frequency grid.
const GRID_STEPS: usize = 4000;

/// The frequency grid the margins are evaluated on, for one sample time:
/// `GRID_STEPS + 1` frequencies log-spaced from 0.01 Hz to Nyquist and
/// `z = e^(j w Ts)` at each. One analysis builds it once and shares it among
/// its loops (its `pow`, `cos` and `sin` were a third of an analysis' cost).
struct Grid {
    sample_time_s: f64,
    frequency_hz: [f64; GRID_STEPS + 1],
    z: [Complex<f64>; GRID_STEPS + 1],
}

impl Grid {
    fn new(ts: f64) -> Self {
        let mut g = Grid {
            sample_time_s: ts,
            frequency_hz: [0.0; GRID_STEPS + 1],
            z: [Complex::new(0.0, 0.0); GRID_STEPS + 1],
        };
        let nyq = core::f64::consts::PI / ts;
        let f_lo = 0.01;
        let f_hi = nyq / (2.0 * core::f64::consts::PI);
        for i in 0..=GRID_STEPS {
            // Log-spaced from 0.01 Hz to Nyquist.
            let f = f_lo * libm::pow(f_hi / f_lo, i as f64 / GRID_STEPS as f64);
            let w = 2.0 * core::f64::consts::PI * f;
            g.frequency_hz[i] = f;
            g.z[i] = Complex::new(libm::cos(w * ts), libm::sin(w * ts));
        }
        g
    }
}

/// The margins of `r`'s loop from its return ratio `l` at `z`, on the grid of
/// [`Analysis`].
fn margins(r: &mut LoopReport, l: &dyn Fn(Complex<f64>) -> Complex<f64>, grid: &Grid) {
    {
        r.modulus_margin = f64::INFINITY;
        r.gain_margin = f64::INFINITY;
        r.phase_margin_deg = f64::INFINITY;
        // The previous grid point: its frequency, L, |L| and |T| = |L| / |1 + L|.
        let mut prev: Option<(f64, Complex<f64>, f64, f64)> = None;
        let mut t_started_above = false;
        for (i, (&f, &z)) in grid.frequency_hz.iter().zip(grid.z.iter()).enumerate() {
            let lz = l(z);
            let d = modulus(lz + 1.0);
            if d < r.modulus_margin {
                r.modulus_margin = d;
                r.sensitivity_peak_hz = f;
            }
            let ml = modulus(lz);
            let t = ml / d;
            if i == 0 {
                t_started_above = t >= core::f64::consts::FRAC_1_SQRT_2;
            }
            if let Some((fp, p, mp, tp)) = prev {
                // Phase crossover: imaginary part changes sign on the negative real axis.
                if p.im * lz.im <= 0.0 && lz.re < 0.0 {
                    let gm = 1.0 / ml;
                    if gm < r.gain_margin {
                        r.gain_margin = gm;
                    }
                }
                // Gain crossover: |L| passes 1; the phase margin is the distance
                // of arg L from -180 deg.
                if (mp - 1.0) * (ml - 1.0) <= 0.0 && mp != ml {
                    let pm = 180.0 - libm::fabs(libm::atan2(lz.im, lz.re).to_degrees());
                    if pm < r.phase_margin_deg {
                        r.phase_margin_deg = pm;
                    }
                    if mp >= 1.0 && ml < 1.0 && r.crossover_hz.is_nan() {
                        r.crossover_hz = log_interpolate(fp, f, libm::log(mp), libm::log(ml), 0.0);
                    }
                }
                let edge = core::f64::consts::FRAC_1_SQRT_2;
                if t_started_above && r.bandwidth_hz.is_nan() && tp >= edge && t < edge {
                    r.bandwidth_hz = log_interpolate(fp, f, libm::log(tp), libm::log(t), libm::log(edge));
                }
            }
            prev = Some((f, lz, ml, t));
        }
        r.sensitivity_peak = 1.0 / r.modulus_margin;
    }
}

/// The frequency between `f0` and `f1` (log-spaced) where `y` (linear in
/// `log f` between `y0` and `y1`) reaches `target`.
fn log_interpolate(f0: f64, f1: f64, y0: f64, y1: f64, target: f64) -> f64 {
    if y1 == y0 {
        return f1;
    }
    let s = ((target - y0) / (y1 - y0)).clamp(0.0, 1.0);
    libm::exp(libm::log(f0) + s * (libm::log(f1) - libm::log(f0)))
}

/// A SISO block in state space, `x+ = A x + B u`, `y = C x + D u` (at most
/// [`N`] states, stored in the top-left corner).
struct StateSpace {
    a: SMatrix<f64, N, N>,
    b: [f64; N],
    c: [f64; N],
    d: f64,
    n: usize,
}

impl StateSpace {
    /// The controllable canonical realisation of a proper `tf`; `None` if its
    /// denominator is zero or its numerator's degree exceeds the denominator's.
    fn of(tf: &Tf) -> Option<Self> {
        let n = tf.den.degree();
        let lead = tf.den.c[n];
        if lead == 0.0 || !lead.is_finite() || tf.num.degree() > n {
            return None;
        }
        let d = tf.num.c[n] / lead;
        let mut a = SMatrix::<f64, N, N>::zeros();
        let (mut b, mut c) = ([0.0; N], [0.0; N]);
        for i in 1..n {
            a[(i - 1, i)] = 1.0;
        }
        for k in 0..n {
            a[(n - 1, k)] = -tf.den.c[k] / lead;
            // The strictly proper part: (num - d den) / den.
            c[k] = (tf.num.c[k] - d * tf.den.c[k]) / lead;
        }
        if n > 0 {
            b[n - 1] = 1.0;
        }
        Some(Self { a, b, c, d, n })
    }
}

/// Balances the leading `n x n` block of `a` in place by a diagonal similarity of
/// powers of 2 (Parlett and Reinsch, as LAPACK's `dgebal`): each row and column
/// pair gets comparable norms, which leaves the eigenvalues unchanged and bounds
/// their rounding by the balanced matrix's norm. At most 100 sweeps.
fn balance(a: &mut SMatrix<f64, N, N>, n: usize) {
    for _ in 0..100 {
        let mut converged = true;
        for i in 0..n {
            let (mut c, mut r) = (0.0, 0.0);
            for j in 0..n {
                if j != i {
                    c += libm::fabs(a[(j, i)]);
                    r += libm::fabs(a[(i, j)]);
                }
            }
            if c == 0.0 || r == 0.0 {
                continue;
            }
            let total = c + r;
            let mut f = 1.0;
            while c < r / 2.0 {
                f *= 2.0;
                c *= 4.0;
            }
            while c > r * 2.0 {
                f /= 2.0;
                c /= 4.0;
            }
            if (c + r) / f < 0.95 * total {
                converged = false;
                for j in 0..n {
                    a[(i, j)] /= f;
                    a[(j, i)] *= f;
                }
            }
        }
        if converged {
            return;
        }
    }
}

/// The closed-loop poles of a compensated loop, as the eigenvalues of the
/// interconnection of its blocks in state space: `u_c = H (x_hat - x)`,
/// `x_hat = P w - G_N u_c`, `v_ctr = -H_c x` (no `H_c` in open loop),
/// `w = v_ctr + Q u_c`, `x = F w`. Each block keeps its own low-order realisation,
/// so poles clustered near `z = 1` (a slow mode sampled fast: the stack's own
/// poles appear in `F`, `P` and `G_N`) stay as well-conditioned as the blocks;
/// the roots of the expanded characteristic polynomial of the same loop are not.
/// `None` if a block has no realisation, the states exceed [`N`], the algebraic
/// loop is singular, or the eigenvalue iteration does not converge.
#[allow(clippy::too_many_arguments)]
fn interconnected_poles(
    hc: Option<&Tf>,
    f: &Tf,
    q: &Tf,
    h: &Tf,
    gn: &Tf,
    p: &Tf,
    stiffened: Option<&Stiffened>,
    out: &mut [Complex<f64>; N],
) -> Option<usize> {
    // Block order, also of the outputs y and inputs u: H, H_c, Q, F, P, G_N, and
    // with `[observer_model]` B, H_S, P_S, G_S, A (zero blocks without it).
    let zero = Tf { num: Poly::from_asc(&[0.0]), den: Poly::one() };
    let (bl, hs, ps, gs, am) = match stiffened {
        Some(s) => (&s.blend, &s.h, &s.p, &s.g, &s.amplifier),
        None => (&zero, &zero, &zero, &zero, &zero),
    };
    let blocks = [h, hc.unwrap_or(&zero), q, f, p, gn, bl, hs, ps, gs, am].map(StateSpace::of);
    let mut offset = [0usize; 11];
    let mut total = 0;
    for (i, b) in blocks.iter().enumerate() {
        offset[i] = total;
        total += b.as_ref()?.n;
    }
    if total > N {
        return None;
    }
    // u = M y: u_H = y_P - y_G - y_F, u_Hc = -y_F, u_F = u_P = y_Hc + y_Q, u_G = y_H;
    // u_Q = u_c: y_H, or with `[observer_model]` y_B + ratio y_HS, and then
    // u_B = y_H, u_HS = y_PS - y_GS - y_F, u_PS = u_A = y_Hc + y_Q,
    // u_GS = y_HS + (y_B - voltage y_A - position y_F) / ratio.
    let mut m = SMatrix::<f64, 11, 11>::zeros();
    m[(0, 4)] = 1.0;
    m[(0, 5)] = -1.0;
    m[(0, 3)] = -1.0;
    m[(1, 3)] = -1.0;
    for row in [3, 4] {
        m[(row, 1)] = 1.0;
        m[(row, 2)] = 1.0;
    }
    m[(5, 0)] = 1.0;
    match stiffened {
        None => m[(2, 0)] = 1.0,
        Some(s) => {
            m[(2, 6)] = 1.0;
            m[(2, 7)] = s.ratio;
            m[(6, 0)] = 1.0;
            m[(7, 8)] = 1.0;
            m[(7, 9)] = -1.0;
            m[(7, 3)] = -1.0;
            for row in [8, 10] {
                m[(row, 1)] = 1.0;
                m[(row, 2)] = 1.0;
            }
            m[(9, 7)] = 1.0;
            m[(9, 6)] = 1.0 / s.ratio;
            m[(9, 10)] = -s.voltage / s.ratio;
            m[(9, 3)] = -s.position / s.ratio;
        }
    }
    let mut a = SMatrix::<f64, N, N>::zeros();
    let mut b = SMatrix::<f64, N, 11>::zeros();
    let mut c = SMatrix::<f64, 11, N>::zeros();
    let mut d = SMatrix::<f64, 11, 11>::zeros();
    for (i, blk) in blocks.iter().enumerate() {
        let blk = blk.as_ref()?;
        let o = offset[i];
        for r in 0..blk.n {
            for k in 0..blk.n {
                a[(o + r, o + k)] = blk.a[(r, k)];
            }
            b[(o + r, i)] = blk.b[r];
            c[(i, o + r)] = blk.c[r];
        }
        d[(i, i)] = blk.d;
    }
    // y = C x + D M y, so y = (I - D M)^-1 C x and x+ = (A + B M (I - D M)^-1 C) x.
    let solve = (SMatrix::<f64, 11, 11>::identity() - d * m).try_inverse()?;
    let mut closed = a + b * m * solve * c;
    if closed.iter().any(|v| !v.is_finite()) {
        return None;
    }
    // The loop mixes metres and volts (gains of 1e6 V/m and more): balanced first,
    // or the eigenvalues carry the large entries' rounding.
    balance(&mut closed, total);
    // The N - total padding eigenvalues are zeros.
    largest_eigenvalues(closed, total, out)
}

/// The return ratio of a compensated loop, broken at the command:
/// `L = H_c F - Q H (P - F) / (1 + H G_N)` (`H_c` absent in open loop), so that
/// `1 + L = 0` is the loop's characteristic equation (module doc). `None` if its
/// degree exceeds the capacity.
fn compensated_return_ratio(hc: Option<&Tf>, f: &Tf, q: &Tf, h: &Tf, gn: &Tf, p: &Tf, obs_char: &Poly) -> Option<Tf> {
    // Q H (P - F) / (1 + H G_N) with H / (1 + H G_N) = nH dGN / obs_char.
    let p_minus_f = p.num.checked_mul(&f.den)?.sub(&f.num.checked_mul(&p.den)?);
    let num = q.num.checked_mul(&h.num)?.checked_mul(&gn.den)?.checked_mul(&p_minus_f)?;
    let den = q.den.checked_mul(obs_char)?.checked_mul(&p.den)?.checked_mul(&f.den)?;
    match hc {
        None => Some(Tf { num: num.scale(-1.0), den }),
        Some(hc) => {
            let first = hc.num.checked_mul(&f.num)?.checked_mul(&q.den)?.checked_mul(obs_char)?.checked_mul(&p.den)?;
            Some(Tf { num: first.sub(&hc.den.checked_mul(&num)?), den: hc.den.checked_mul(&den)? })
        }
    }
}

/// The return ratio of a compensated loop with the stiffened observer,
/// `L = H_c F - Q M` with `M` of [`Blocks::observer_gain`], as one rational
/// function (`H_c` absent in open loop). With `P = N_P / (D_G A_d)`,
/// `P_S = N_PS / (D_GS A_d)` and `F = N_F / D_F`, `D_F = D_mech A_d`:
/// `M = (N_B N_H (N_P D_F - N_F D_P) D_HS D_GS + N_HS T_2 D_B O_N) / (D_B O_N A_d D_F O_S)`
/// with `O_N`, `O_S` the two observers' characteristic polynomials and
/// `T_2 = ratio (N_PS D_F - N_F D_PS) + N_GS (voltage N_A D_mech + position N_F) A_d`.
/// `None` if its degree exceeds the capacity.
fn stiffened_return_ratio(hc: Option<&Tf>, b: &Blocks, q: &Tf, s: &Stiffened) -> Option<Tf> {
    let (f, h, gn, p) = (&b.f, &b.h, &b.gn, &b.p);
    let ad = &s.amplifier.den;
    let obs_n = h.den.checked_mul(&gn.den)?.add(&h.num.checked_mul(&gn.num)?);
    let obs_s = s.h.den.checked_mul(&s.g.den)?.add(&s.h.num.checked_mul(&s.g.num)?);
    let pf = p.num.checked_mul(&f.den)?.sub(&f.num.checked_mul(&p.den)?);
    let psf = s.p.num.checked_mul(&f.den)?.sub(&f.num.checked_mul(&s.p.den)?);
    let direct = s.amplifier.num.checked_mul(&s.mech_den)?.scale(s.voltage).add(&f.num.scale(s.position));
    let t2 = psf.scale(s.ratio).add(&s.g.num.checked_mul(&direct)?.checked_mul(ad)?);
    let m_num = s
        .blend
        .num
        .checked_mul(&h.num)?
        .checked_mul(&pf)?
        .checked_mul(&s.h.den)?
        .checked_mul(&s.g.den)?
        .add(&s.h.num.checked_mul(&t2)?.checked_mul(&s.blend.den)?.checked_mul(&obs_n)?);
    // M's denominator without D_F (which F's numerator shares with H_c F).
    let m_den_f = s.blend.den.checked_mul(&obs_n)?.checked_mul(ad)?.checked_mul(&obs_s)?;
    let m_den = m_den_f.checked_mul(&f.den)?;
    let qm_num = q.num.checked_mul(&m_num)?;
    match hc {
        None => Some(Tf { num: qm_num.scale(-1.0), den: q.den.checked_mul(&m_den)? }),
        Some(hc) => {
            let first = hc.num.checked_mul(&f.num)?.checked_mul(&q.den)?.checked_mul(&m_den_f)?;
            Some(Tf {
                num: first.sub(&hc.den.checked_mul(&qm_num)?),
                den: hc.den.checked_mul(&q.den)?.checked_mul(&m_den)?,
            })
        }
    }
}

/// The loop analysis of a kernel configuration on a rig.
///
/// Each loop's margins are those of its return ratio `L` (`1 + L = 0` is its
/// characteristic equation), on a log-spaced grid of 4001 frequencies from
/// 0.01 Hz to Nyquist: the observer's `L = H G_N` broken at `u_c`; the position
/// loop's `L = H_c F` broken at the command; the compensated loops'
/// `L = H_c F - Q H (P - F) / (1 + H G_N)` broken at the command (`H_c = 0` in
/// open loop), whose sensitivity `1 / (1 + L)` is the command's response to a
/// disturbance injected there. With the nominal model equal to the rig, `P = F`
/// and the compensated open loop has `L = 0` (margins 1 and infinite).
/// The PID baseline's loop (with `[pid]`) has `L = C F`, broken at the command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Analysis {
    /// The observer's own loop, `1 + H G_N = 0` (no plant involved).
    pub observer: LoopReport,
    /// The position loop on the rig, `1 + H_c F = 0` (uncompensated).
    pub position: LoopReport,
    /// The compensated open loop, observer feeding back through the rig.
    pub compensated_open_loop: LoopReport,
    /// The compensated position loop (both laws and the rig coupled).
    pub compensated_position: LoopReport,
    /// The position loop on the rig's small-signal plant (see [`small_signal_plant`]).
    pub small_signal_position: LoopReport,
    /// The compensated open loop on the small-signal plant.
    pub small_signal_compensated_open_loop: LoopReport,
    /// The compensated position loop on the small-signal plant.
    pub small_signal_compensated_position: LoopReport,
    /// The PID baseline's position loop on the rig (`None`: no `[pid]`).
    pub pid_position: Option<LoopReport>,
    /// The PID baseline's position loop on the small-signal plant.
    pub small_signal_pid_position: Option<LoopReport>,
    /// The position loop with `[learning.controller]`'s gains, as the learned
    /// feed-forward runs it (`None`: no `[learning.controller]`).
    pub learning_position: Option<LoopReport>,
    /// The same on the small-signal plant.
    pub small_signal_learning_position: Option<LoopReport>,
    /// The compensated position loop with `[learning.controller]`'s gains.
    pub learning_compensated_position: Option<LoopReport>,
    /// The same on the small-signal plant.
    pub small_signal_learning_compensated_position: Option<LoopReport>,
    /// The stiffened observer's own loop, `1 + H_S G_S = 0` (`None`: no
    /// `[observer_model]`). Its coupling with the nominal observer and the rig
    /// is in the compensated loops.
    pub stiffened_observer: Option<LoopReport>,
}

/// The stack as small, fast motions see it. For an increment, (*) of
/// [`crate::duhem`] gives `dv_h = (C dv + T dx) / den`, so the force
/// `T (dv - dv_h)` is `T (1 - C/den) dv - (T^2/den) dx`: a smaller transformer
/// ratio and a stiffer spring. Evaluated at `den = b + C` (the coefficient on the
/// loop's centre line). On the reference rig: `T 7 -> 4.2 N/V`, `k 13.3 -> 18.2 N/um`.
/// The hysteresis is not only an additive disturbance: the compensated loops
/// must stay stable on this plant too.
pub fn small_signal_plant(plant: &PlantParams) -> PlantParams {
    let den = plant.hysteresis.b_f + plant.capacitance_f;
    let t = plant.transformer_ratio_n_per_v;
    PlantParams {
        transformer_ratio_n_per_v: t * (den - plant.capacitance_f) / den,
        stiffness_n_per_m: plant.stiffness_n_per_m + t * t / den,
        ..*plant
    }
}

impl Analysis {
    /// Analyses `kernel` (gains, nominal model, filter) on a rig whose true
    /// mechanics are `plant` behind an amplifier of lag `amplifier_tau_s`.
    pub fn new(kernel: &KernelParams, plant: &PlantParams) -> Self {
        let grid = Grid::new(kernel.sample_time_s);
        let [observer, position, compensated_open_loop, compensated_position, pid] = Self::loops(kernel, plant, &grid);
        let [_, small_signal_position, small_signal_compensated_open_loop, small_signal_compensated_position, ss_pid] =
            Self::loops(kernel, &small_signal_plant(plant), &grid);
        let configured = kernel.pid.is_some();
        let stiffened_observer = kernel.observer_model.map(|m| {
            let ts = kernel.sample_time_s;
            let fg = LowPass::gain_for(kernel.filter.velocity_cutoff_hz, ts);
            let (h, g) = (law(&m.gains(), ts, fg), nominal_tf(&m.stiffened(&kernel.nominal), ts));
            report(&h.den.mul(&g.den).add(&h.num.mul(&g.num)), Some(&h.series(&g)), &grid)
        });
        let learning = kernel.learning.and_then(|l| l.controller).map(|_| {
            let k = learning_kernel(kernel);
            let [_, pos, _, comp, _] = Self::loops(&k, plant, &grid);
            let [_, ss_pos, _, ss_comp, _] = Self::loops(&k, &small_signal_plant(plant), &grid);
            (pos, ss_pos, comp, ss_comp)
        });
        Self {
            learning_position: learning.map(|l| l.0),
            small_signal_learning_position: learning.map(|l| l.1),
            learning_compensated_position: learning.map(|l| l.2),
            small_signal_learning_compensated_position: learning.map(|l| l.3),
            observer,
            position,
            compensated_open_loop,
            compensated_position,
            small_signal_position,
            small_signal_compensated_open_loop,
            small_signal_compensated_position,
            pid_position: configured.then_some(pid),
            small_signal_pid_position: configured.then_some(ss_pid),
            stiffened_observer,
        }
    }

    fn loops(kernel: &KernelParams, plant: &PlantParams, grid: &Grid) -> [LoopReport; 5] {
        let b = Blocks::new(kernel, plant);
        let (h, hc, gn, f, p) = (&b.h, &b.hc, &b.gn, &b.f, &b.p);
        let obs_char = h.den.mul(&gn.den).add(&h.num.mul(&gn.num));
        let pos_char = hc.den.mul(&f.den).add(&hc.num.mul(&f.num));
        // The coupled loops' poles: eigenvalues of their state-space interconnection
        // (the roots of their expanded characteristic polynomials, of degree up to 16
        // with the stack's poles in it twice, are ill-conditioned for a slow mode
        // sampled fast).
        let mut open_poles = [Complex::new(0.0, 0.0); N];
        let st = b.stiffened.as_ref();
        let n_open = interconnected_poles(None, f, &b.q_open, h, gn, p, st, &mut open_poles);
        let mut comp_poles = [Complex::new(0.0, 0.0); N];
        let n_comp = interconnected_poles(Some(hc), f, &b.q_pos, h, gn, p, st, &mut comp_poles);
        let l_obs = h.series(gn);
        let l_pos = hc.series(f);
        let (l_open, l_comp) = match st {
            None => (
                compensated_return_ratio(None, f, &b.q_open, h, gn, p, &obs_char),
                compensated_return_ratio(Some(hc), f, &b.q_pos, h, gn, p, &obs_char),
            ),
            Some(s) => {
                (stiffened_return_ratio(None, &b, &b.q_open, s), stiffened_return_ratio(Some(hc), &b, &b.q_pos, s))
            }
        };
        let open = report_with_poles(open_poles, n_open, l_open.as_ref(), grid);
        let comp = report_with_poles(comp_poles, n_comp, l_comp.as_ref(), grid);
        let pid = b.pid.map(|c| {
            let char = c.den.mul(&f.den).add(&c.num.mul(&f.num));
            report(&char, Some(&c.series(f)), grid)
        });
        [
            report(&obs_char, Some(&l_obs), grid),
            report(&pos_char, Some(&l_pos), grid),
            open,
            comp,
            pid.unwrap_or(EMPTY_REPORT),
        ]
    }

    /// The report that governs a mode: the loop the kernel closes in it
    /// (`None` for `position_pid` without `[pid]`).
    pub fn for_mode(&self, mode: Mode, compensation: bool) -> Option<&LoopReport> {
        match (mode, compensation) {
            (Mode::PositionPid, _) => self.pid_position.as_ref(),
            (Mode::Position, true) => Some(&self.compensated_position),
            (Mode::Position, false) => Some(&self.position),
            (_, true) => Some(&self.compensated_open_loop),
            (_, false) => Some(&self.observer),
        }
    }

    /// `Err` naming the first unstable loop, for refusing a gain set.
    pub fn check(&self) -> Result<(), UnstableLoop> {
        for (name, r) in [
            ("observer", &self.observer),
            ("position", &self.position),
            ("compensated open loop", &self.compensated_open_loop),
            ("compensated position", &self.compensated_position),
            ("small-signal position", &self.small_signal_position),
            ("small-signal compensated open loop", &self.small_signal_compensated_open_loop),
            ("small-signal compensated position", &self.small_signal_compensated_position),
        ] {
            if !r.is_stable() {
                return Err(UnstableLoop { loop_name: name, spectral_radius: r.spectral_radius });
            }
        }
        for (name, r) in [
            ("pid position", &self.pid_position),
            ("small-signal pid position", &self.small_signal_pid_position),
            ("learning position", &self.learning_position),
            ("small-signal learning position", &self.small_signal_learning_position),
            ("learning compensated position", &self.learning_compensated_position),
            ("small-signal learning compensated position", &self.small_signal_learning_compensated_position),
            ("stiffened observer", &self.stiffened_observer),
        ] {
            if let Some(r) = r.filter(|r| !r.is_stable()) {
                return Err(UnstableLoop { loop_name: name, spectral_radius: r.spectral_radius });
            }
        }
        Ok(())
    }
}

/// A gain set whose sampled loop is unstable, or a loop that cannot be
/// analysed (its characteristic polynomial is not finite or its roots do not
/// converge: `spectral_radius` is then NaN).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub struct UnstableLoop {
    /// Which loop.
    pub loop_name: &'static str,
    /// Its largest pole modulus (NaN: not computable).
    pub spectral_radius: f64,
}

impl core::fmt::Display for UnstableLoop {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        if self.spectral_radius.is_nan() {
            write!(
                f,
                "the {} loop cannot be analysed: its characteristic polynomial is not finite or its roots do not converge; the gains, the nominal model, the rig and the filters together are far outside a usable range (see docs/gains.md)",
                self.loop_name
            )
        } else {
            write!(
                f,
                "the {} loop is unstable with these gains: largest closed-loop pole |z| = {:.4} (must be < 1); lower k_u or the velocity filter cut-off (see docs/gains.md)",
                self.loop_name, self.spectral_radius
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn margins_of_a_sampled_integrator() {
        // L = k / (z - 1): |L| = 1 at 2 sin(w Ts / 2) = k, arg L = -(90 deg + w Ts / 2),
        // closed loop T = k / (z - 1 + k).
        let (k, ts) = (0.3, 1e-4);
        let l = Tf { num: Poly::from_asc(&[k]), den: Poly::from_asc(&[-1.0, 1.0]) };
        let r = report(&Poly::from_asc(&[k - 1.0, 1.0]), Some(&l), &Grid::new(ts));
        let wc = 2.0 * libm::asin(k / 2.0) / ts;
        let fc = wc / (2.0 * core::f64::consts::PI);
        assert!((r.crossover_hz - fc).abs() < 1e-3 * fc, "{} vs {fc}", r.crossover_hz);
        let pm = 90.0 - (wc * ts / 2.0).to_degrees();
        assert!((r.phase_margin_deg - pm).abs() < 0.2, "{} vs {pm}", r.phase_margin_deg);
        assert_eq!(r.gain_margin, f64::INFINITY); // the phase stays above -180 deg below Nyquist
        let t = |f: f64| {
            let w = 2.0 * core::f64::consts::PI * f * ts;
            let z = Complex::new(libm::cos(w), libm::sin(w));
            modulus(Complex::new(k, 0.0) / (z - 1.0 + k))
        };
        assert!((t(r.bandwidth_hz) - core::f64::consts::FRAC_1_SQRT_2).abs() < 2e-3, "{}", t(r.bandwidth_hz));
        assert!((r.sensitivity_peak - 1.0 / r.modulus_margin).abs() < 1e-12);
        // |1 + L| is smallest at Nyquist (z = -1): |1 - k/2|.
        assert!((r.modulus_margin - (1.0 - k / 2.0)).abs() < 1e-6, "{}", r.modulus_margin);
        let resp = r.open_loop_response(fc).expect("has L");
        assert!((modulus(resp) - 1.0).abs() < 2e-3);
        let (num, den) = r.open_loop_coefficients().expect("has L");
        assert_eq!((num[N], den[N - 1], den[N]), (k, 1.0, -1.0));
    }

    /// The default configuration without `[observer_model]`, with the round-3
    /// gains and filters (docs/gains.md), which are stable without it.
    fn round_3() -> crate::config::Config {
        let mut cfg = crate::config::Config::default_config().expect("valid");
        cfg.observer_model = None;
        cfg.observer = SmcGains { c: 10500.0, d: 20800.0, k_u: 0.0103 };
        cfg.controller = SmcGains { c: 296000.0, d: 200000.0, k_u: 2.15e-5 };
        cfg.filter.velocity_cutoff_hz = 2050.0;
        cfg.filter.compensation_cutoff_hz = 695.0;
        cfg.filter.position_compensation_cutoff_hz = 176.0;
        cfg.filter.compensation_lead_s = 2.3e-5;
        cfg.filter.compensation_lead_cutoff_hz = 466.0;
        cfg.validate().expect("the round-3 configuration is valid");
        cfg
    }

    #[test]
    fn stiffened_return_ratios_equal_the_blocks() {
        let cfg = crate::config::Config::default_config().expect("valid");
        assert!(cfg.observer_model.is_some());
        for delay in [0.0, 0.5e-4, 1e-4] {
            let mut k = cfg.kernel_params();
            k.delay_s = delay;
            for plant in [cfg.plant, small_signal_plant(&cfg.plant)] {
                let b = Blocks::new(&k, &plant);
                let s = b.stiffened.as_ref().expect("stiffened");
                for (position, hc, q) in [(false, None, &b.q_open), (true, Some(&b.hc), &b.q_pos)] {
                    let l = stiffened_return_ratio(hc, &b, q, s).expect("within the capacity");
                    for f_hz in [1.0, 37.0, 600.0, 2000.0, 4900.0] {
                        let w = 2.0 * core::f64::consts::PI * f_hz * k.sample_time_s;
                        let z = Complex::new(libm::cos(w), libm::sin(w));
                        let (a, e) = (l.eval(z), b.compensated_return_ratio_at(position, z));
                        // Near z = 1 the expanded polynomials lose a few digits.
                        assert!(modulus(a - e) <= 1e-4 * (1.0 + modulus(e)), "{delay} {position} {f_hz}: {a} vs {e}");
                    }
                }
            }
        }
    }

    #[test]
    fn compensated_return_ratios_carry_the_closed_loop_poles() {
        let cfg = round_3();
        let a = cfg.analysis();
        for r in [
            &a.compensated_position,
            &a.compensated_open_loop,
            &a.small_signal_compensated_position,
            &a.small_signal_compensated_open_loop,
        ] {
            let l = r.open_loop.expect("a return ratio");
            // 1 + L = (num + den) / den: num + den is the characteristic polynomial,
            // so its roots are the closed-loop poles.
            let mut roots = [Complex::new(0.0, 0.0); N];
            let n = l.num.add(&l.den).roots(&mut roots).expect("finite, converged");
            assert_eq!(n, r.pole_count);
            let radius = roots[..n].iter().fold(0.0f64, |m, p| m.max(modulus(*p)));
            // The rig's mechanics equal the nominal ones here, so the expanded polynomial has
            // (near-)repeated roots, which a root finder resolves to a few 1e-4 only (default
            // gains: 0.74568 from the roots, 0.74617 from the state-space eigenvalues); the
            // same tolerance as the pole-by-pole check below.
            assert!((radius - r.spectral_radius).abs() < 2e-3, "{radius} vs {}", r.spectral_radius);
            let mut a: [f64; N] = [0.0; N];
            let mut b: [f64; N] = [0.0; N];
            for i in 0..n {
                a[i] = modulus(roots[i]);
                b[i] = modulus(r.poles[i]);
            }
            a[..n].sort_by(|x, y| x.total_cmp(y));
            b[..n].sort_by(|x, y| x.total_cmp(y));
            for i in 0..n {
                assert!((a[i] - b[i]).abs() < 2e-3, "pole {i}: {} vs {}", a[i], b[i]);
            }
            assert!(r.modulus_margin > 0.0 && r.modulus_margin.is_finite());
        }
        // On the nominal plant the compensated open loop has no feedback: L = 0.
        let exact = Analysis::new(&cfg.kernel_params(), &cfg.nominal);
        assert!((exact.compensated_open_loop.modulus_margin - 1.0).abs() < 1e-6);
        assert!(exact.compensated_open_loop.crossover_hz.is_nan());
    }

    /// The closed loop of `interconnected_poles`, run in time from `x0` with each
    /// block's difference equation and the algebraic loop solved in signal order
    /// (no matrix, no eigenvalue solver): the growth rate per period of its state
    /// over the last `m` of `k` periods, the state rescaled every period.
    fn simulated_rate(blocks: &[&Tf; 6], k: usize, m: usize) -> f64 {
        let bl = blocks.map(|t| StateSpace::of(t).expect("a realisation"));
        let mut xs = [[0.0; N]; 6];
        for (i, x) in xs.iter_mut().enumerate() {
            for (j, v) in x.iter_mut().enumerate().take(bl[i].n) {
                *v = 1.0 + 0.1 * (i + j) as f64;
            }
        }
        let out = |b: &StateSpace, x: &[f64; N], u: f64| b.c.iter().zip(x).map(|(c, x)| c * x).sum::<f64>() + b.d * u;
        let mut log_growth = 0.0;
        for step in 0..k {
            // Blocks 3, 4, 5 (F, P, G_N) are strictly proper: their outputs come first.
            let (yf, yp, yg) = (out(&bl[3], &xs[3], 0.0), out(&bl[4], &xs[4], 0.0), out(&bl[5], &xs[5], 0.0));
            let uh = yp - yg - yf;
            let yh = out(&bl[0], &xs[0], uh);
            let uhc = -yf;
            let yhc = out(&bl[1], &xs[1], uhc);
            let yq = out(&bl[2], &xs[2], yh);
            let w = yhc + yq;
            let inputs = [uh, uhc, yh, w, w, yh];
            let mut norm2 = 0.0;
            for i in 0..6 {
                let b = &bl[i];
                let mut next = [0.0; N];
                for (r, nr) in next.iter_mut().enumerate().take(b.n) {
                    *nr = (0..b.n).map(|c| b.a[(r, c)] * xs[i][c]).sum::<f64>() + b.b[r] * inputs[i];
                    norm2 += *nr * *nr;
                }
                xs[i] = next;
            }
            let norm = libm::sqrt(norm2);
            for x in xs.iter_mut() {
                for v in x.iter_mut() {
                    *v /= norm;
                }
            }
            if step >= k - m {
                log_growth += libm::log(norm);
            }
        }
        libm::exp(log_growth / m as f64)
    }

    #[test]
    fn coupled_poles_of_a_slow_mode_sampled_fast() {
        // 100 g on 1 N/um (first mode 503 Hz) sampled at 50 kHz, the rig 10 % stiffer than
        // the nominal model, slow laws (the tuner's starting point): the stack's own poles,
        // in F, P and G_N, cluster near z = 1 (docs/tuning.md, "slow modes sampled fast").
        let cfg = crate::config::Config::default_config().expect("valid");
        let mut kernel = cfg.kernel_params();
        kernel.observer_model = None;
        let ts = 2.0e-5;
        kernel.sample_time_s = ts;
        let (m, k, t) = (0.1, 1.0e6, 1.33);
        kernel.nominal.mass_kg = m;
        kernel.nominal.stiffness_n_per_m = k;
        kernel.nominal.damping_n_s_per_m = 2.0 * 0.05 * libm::sqrt(k * m);
        kernel.nominal.transformer_ratio_n_per_v = t;
        let mut plant = kernel.nominal;
        plant.stiffness_n_per_m *= 1.1;
        let unit = k * ts * ts / t;
        for g in [&mut kernel.observer, &mut kernel.controller] {
            *g = SmcGains { k_u: 1.0e-3 * unit, c: 1.0 / ts, d: 1.0 / ts };
        }
        let q_hz = 1.0 / (2.0 * core::f64::consts::PI * 1.0e-3);
        kernel.filter.compensation_cutoff_hz = q_hz;
        kernel.filter.position_compensation_cutoff_hz = q_hz;
        kernel.filter.velocity_cutoff_hz = 0.4 * 0.5 / ts;
        kernel.filter.compensation_lead_s = 0.0;
        kernel.delay_s = 0.0;
        let fg = LowPass::gain_for(kernel.filter.velocity_cutoff_hz, ts);
        let h = law(&kernel.observer, ts, fg);
        let hc = law(&kernel.controller, ts, fg);
        let gn = nominal_tf(&kernel.nominal, ts);
        let tau = kernel.amplifier.time_constant_s;
        let amplified = |p: &PlantParams| {
            let (num, den) = AmplifiedMechanics::zoh_delayed(p, tau, ts, 0.0).position_tf();
            Tf { num: Poly::from_desc(&num), den: Poly::from_desc(&den) }
        };
        let (f, p) = (amplified(&plant), amplified(&kernel.nominal));
        let q = compensation_tf(q_hz, &kernel.filter, ts);
        let zero = Tf { num: Poly::from_asc(&[0.0]), den: Poly::one() };
        for (hc, name) in [(Some(&hc), "compensated position"), (None, "compensated open loop")] {
            let mut poles = [Complex::new(0.0, 0.0); N];
            let n = interconnected_poles(hc, &f, &q, &h, &gn, &p, None, &mut poles).expect("computable");
            let radius = poles[..n].iter().fold(0.0f64, |a, z| a.max(modulus(*z)));
            let rate = simulated_rate(&[&h, hc.unwrap_or(&zero), &q, &f, &p, &gn], 400_000, 200_000);
            assert!(radius < 1.0, "{name}: {radius}");
            assert!((radius - rate).abs() < 2e-5, "{name}: eigenvalues {radius}, simulated {rate}");
        }
        // The analysis reports the same stable loops (the expanded polynomial's roots
        // reported |z| = 1.0007-1.014 for such stacks).
        let a = Analysis::new(&kernel, &plant);
        for r in [&a.compensated_position, &a.compensated_open_loop] {
            assert!(r.is_stable(), "{}", r.spectral_radius);
        }
    }

    #[test]
    fn polynomial_roots() {
        // (z - 0.5)(z + 0.25)(z - 2) = z^3 - 2.25 z^2 + 0.375 z + 0.25
        let p = Poly::from_desc(&[1.0, -2.25, 0.375, 0.25]);
        let mut r = [Complex::new(0.0, 0.0); N];
        let n = p.roots(&mut r);
        assert_eq!(n, Some(3));
        let mut mods: [f64; 3] = [modulus(r[0]), modulus(r[1]), modulus(r[2])];
        mods.sort_by(|a, b| a.partial_cmp(b).unwrap_or(core::cmp::Ordering::Equal));
        assert!(
            (mods[0] - 0.25).abs() < 1e-9 && (mods[1] - 0.5).abs() < 1e-9 && (mods[2] - 2.0).abs() < 1e-9,
            "{mods:?}"
        );
    }
}
