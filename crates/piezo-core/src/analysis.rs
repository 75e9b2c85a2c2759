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

use nalgebra::{Complex, SMatrix, Schur};

use crate::discrete::{AmplifiedMechanics, Mechanics};
use crate::filter::LowPass;
use crate::kernel::Mode;
use crate::params::{FilterParams, KernelParams, PlantParams, SmcGains};

/// `|z|`.
fn modulus(z: Complex<f64>) -> f64 {
    libm::hypot(z.re, z.im)
}

/// Largest polynomial degree handled.
const N: usize = 16;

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

    fn eval(&self, z: Complex<f64>) -> Complex<f64> {
        self.c.iter().rev().fold(Complex::new(0.0, 0.0), |acc, a| acc * z + *a)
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
        let schur = Schur::try_new(sub, f64::EPSILON, MAX_SCHUR_ITERATIONS)?;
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
}

/// The bound on the Schur (QR) iterations of one eigenvalue problem: LAPACK
/// allows 30 per eigenvalue; this is 30 per row of the 16 x 16 companion matrix.
const MAX_SCHUR_ITERATIONS: usize = 30 * N;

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

/// Stability of one loop, or of the whole closed loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopReport {
    /// Closed-loop poles (only the first `pole_count` are set).
    pub poles: [Complex<f64>; N],
    /// Number of poles.
    pub pole_count: usize,
    /// Largest pole modulus; below 1 means stable.
    pub spectral_radius: f64,
    /// Smallest `|1 + L|` over frequency (the modulus margin), for single loops;
    /// `NaN` for the coupled loop.
    pub modulus_margin: f64,
    /// Gain margin as a factor (`inf` when the phase never crosses -180 deg);
    /// `NaN` for the coupled loop.
    pub gain_margin: f64,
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

    /// The slowest closed-loop time constant in s (from the largest pole).
    pub fn slowest_time_constant_s(&self, sample_time_s: f64) -> f64 {
        if self.spectral_radius <= 0.0 {
            0.0
        } else {
            -sample_time_s / libm::log(self.spectral_radius)
        }
    }
}

fn report(char_poly: &Poly, open_loop: Option<&Tf>, ts: f64) -> LoopReport {
    let mut poles = [Complex::new(0.0, 0.0); N];
    let Some(n) = char_poly.roots(&mut poles) else {
        // Not computable: reported as NaN, which is neither stable nor unstable.
        return LoopReport {
            poles,
            pole_count: 0,
            spectral_radius: f64::NAN,
            modulus_margin: f64::NAN,
            gain_margin: f64::NAN,
        };
    };
    let spectral_radius = poles[..n].iter().fold(0.0f64, |m, p| m.max(modulus(*p)));
    let (mut modulus_margin, mut gain_margin) = (f64::NAN, f64::NAN);
    if let Some(l) = open_loop {
        modulus_margin = f64::INFINITY;
        gain_margin = f64::INFINITY;
        let nyq = core::f64::consts::PI / ts;
        let steps = 4000;
        let mut prev: Option<Complex<f64>> = None;
        for i in 0..=steps {
            // Log-spaced from 0.01 Hz to Nyquist.
            let w = 2.0
                * core::f64::consts::PI
                * 0.01
                * libm::pow(nyq / (2.0 * core::f64::consts::PI * 0.01), i as f64 / steps as f64);
            let z = Complex::new(libm::cos(w * ts), libm::sin(w * ts));
            let lz = l.eval(z);
            let d = modulus(lz + 1.0);
            if d < modulus_margin {
                modulus_margin = d;
            }
            if let Some(p) = prev {
                // Phase crossover: imaginary part changes sign on the negative real axis.
                if p.im * lz.im <= 0.0 && lz.re < 0.0 {
                    let gm = 1.0 / modulus(lz);
                    if gm < gain_margin {
                        gain_margin = gm;
                    }
                }
            }
            prev = Some(lz);
        }
    }
    LoopReport { poles, pole_count: n, spectral_radius, modulus_margin, gain_margin }
}

/// The loop analysis of a kernel configuration on a rig.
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
        let [observer, position, compensated_open_loop, compensated_position] = Self::loops(kernel, plant);
        let [_, small_signal_position, small_signal_compensated_open_loop, small_signal_compensated_position] =
            Self::loops(kernel, &small_signal_plant(plant));
        Self {
            observer,
            position,
            compensated_open_loop,
            compensated_position,
            small_signal_position,
            small_signal_compensated_open_loop,
            small_signal_compensated_position,
        }
    }

    fn loops(kernel: &KernelParams, plant: &PlantParams) -> [LoopReport; 4] {
        let ts = kernel.sample_time_s;
        let fg = LowPass::gain_for(kernel.filter.velocity_cutoff_hz, ts);
        let h = law(&kernel.observer, ts, fg);
        let hc = law(&kernel.controller, ts, fg);
        let gn = nominal_tf(&kernel.nominal, ts);
        let am = AmplifiedMechanics::zoh(plant, kernel.amplifier.time_constant_s, ts);
        let (fnum, fden) = am.position_tf();
        let f = Tf { num: Poly::from_desc(&fnum), den: Poly::from_desc(&fden) };
        // The amplifier: v(k) = e v(k-1) + (1 - e) v_cmd(k-1), A(z) = (1 - e) / (z - e).
        let e = libm::exp(-ts / kernel.amplifier.time_constant_s);
        let (an, ad) = (Poly::from_asc(&[1.0 - e]), Poly::from_asc(&[-e, 1.0]));
        // The observer's prediction from the commands, with the nominal mechanics:
        // P(z) = c (zI - phi)^-1 (phi_v A(z) + gamma_cmd).
        let nom = AmplifiedMechanics::zoh(&kernel.nominal, kernel.amplifier.time_constant_s, ts);
        let phi_v = nalgebra::Vector2::new(nom.phi[(0, 2)], nom.phi[(1, 2)]);
        let gamma_cmd = nalgebra::Vector2::new(nom.gamma[0], nom.gamma[1]);
        let nv = Poly::from_desc(&nom.mechanical_numerator(&phi_v));
        let nc = Poly::from_desc(&nom.mechanical_numerator(&gamma_cmd));
        let p = Tf { num: nv.mul(&an).add(&nc.mul(&ad)), den: gn.den.mul(&ad) };

        let obs_char = h.den.mul(&gn.den).add(&h.num.mul(&gn.num));
        let pos_char = hc.den.mul(&f.den).add(&hc.num.mul(&f.num));
        // The compensation's Q-filter on u_c, one cut-off per mode, with its lead.
        let q_open = compensation_tf(kernel.filter.compensation_cutoff_hz, &kernel.filter, ts);
        let q_pos = compensation_tf(kernel.filter.position_compensation_cutoff_hz, &kernel.filter, ts);
        // (dC dF + nC nF)(dH dN + nH nN) dP dQ - nQ nH dC dN (nP dF - nF dP)
        let coupling =
            |dc: &Poly, q: &Tf| q.num.mul(&h.num).mul(dc).mul(&gn.den).mul(&p.num.mul(&f.den).sub(&f.num.mul(&p.den)));
        let open_char = f.den.mul(&obs_char).mul(&p.den).mul(&q_open.den).sub(&coupling(&Poly::one(), &q_open));
        let comp_char = pos_char.mul(&obs_char).mul(&p.den).mul(&q_pos.den).sub(&coupling(&hc.den, &q_pos));
        let l_obs = h.series(&gn);
        let l_pos = hc.series(&f);
        [
            report(&obs_char, Some(&l_obs), ts),
            report(&pos_char, Some(&l_pos), ts),
            report(&open_char, None, ts),
            report(&comp_char, None, ts),
        ]
    }

    /// The report that governs a mode: the loop the kernel closes in it.
    pub fn for_mode(&self, mode: Mode, compensation: bool) -> &LoopReport {
        match (mode, compensation) {
            (Mode::Position, true) => &self.compensated_position,
            (Mode::Position, false) => &self.position,
            (_, true) => &self.compensated_open_loop,
            (_, false) => &self.observer,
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
