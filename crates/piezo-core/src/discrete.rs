//! Exact zero-order-hold discretisation of the small linear models the kernel and
//! the loop analysis use. Computed once at construction, never in the step.

use nalgebra::{Matrix2, Matrix3, Matrix4, SMatrix, Vector2, Vector3};

use crate::params::PlantParams;

/// The nominal mechanical model `m x'' + c x' + k x = T u` sampled with a held
/// input: `s(k+1) = phi s(k) + gamma u(k)`, `s = [x, x']`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mechanics {
    /// State transition over one period.
    pub phi: Matrix2<f64>,
    /// Input gain over one period, per V.
    pub gamma: Vector2<f64>,
}

impl Mechanics {
    /// Discretises the mechanical part of `p` for a period `ts`.
    pub fn zoh(p: &PlantParams, ts: f64) -> Self {
        let (m, c, k, t) = (p.mass_kg, p.damping_n_s_per_m, p.stiffness_n_per_m, p.transformer_ratio_n_per_v);
        // Augmented matrix [[A, B], [0, 0]] * Ts, exponentiated.
        #[rustfmt::skip]
        let aug = Matrix3::new(
            0.0,      1.0,      0.0,
            -k / m,   -c / m,   t / m,
            0.0,      0.0,      0.0,
        ) * ts;
        let e = expm(&aug);
        Self {
            phi: Matrix2::new(e[(0, 0)], e[(0, 1)], e[(1, 0)], e[(1, 1)]),
            gamma: Vector2::new(e[(0, 2)], e[(1, 2)]),
        }
    }

    /// The transfer function from input to position, `num(z) / den(z)`, with
    /// coefficients in descending powers of z (den monic, degree 2; num degree 1).
    pub fn position_tf(&self) -> ([f64; 2], [f64; 3]) {
        let den = charpoly2(&self.phi);
        // num = det(zI - phi + gamma c^T) - det(zI - phi), c = [1, 0].
        let closed = self.phi - Matrix2::new(self.gamma[0], 0.0, self.gamma[1], 0.0);
        let d2 = charpoly2(&closed);
        ([d2[1] - den[1], d2[2] - den[2]], den)
    }
}

/// The low-frequency group delay in s of a sampled transfer function
/// `num(z) / den(z)` (descending powers of z): `H(e^{jwTs}) ~ H(1) e^{-jw delay}`
/// for small `w`, i.e. `delay = Ts (den'(1) / den(1) - num'(1) / num(1))`.
/// Sampling a ~10 kHz mode at 10 kHz makes it large: the nominal mechanics'
/// staircase response lags by about 3.7 periods (its ringing, seen at the
/// sampling instants, aliases to a slow approach).
pub fn dc_group_delay_s(num: &[f64], den: &[f64], ts: f64) -> f64 {
    let at_one = |p: &[f64]| {
        let n = p.len().saturating_sub(1);
        let value: f64 = p.iter().sum();
        let slope: f64 = p.iter().enumerate().map(|(i, c)| c * (n - i) as f64).sum();
        slope / value
    };
    ts * (at_one(den) - at_one(num))
}

/// The amplifier (first-order lag `tau`) in series with the mechanics, sampled
/// with a held command that takes effect `delay` after the sampling instant
/// (zero-order hold with a fractional input delay, `0 <= delay <= Ts`): state
/// `[x, x', v]`,
///
/// ```text
/// s(k+1) = phi s(k) + gamma u(k) + gamma_delayed u(k-1)
/// ```
///
/// with `gamma = int_0^{Ts-delay} e^{A t} B dt` (the new command, applied for
/// `Ts - delay`) and `gamma_delayed = e^{A (Ts-delay)} int_0^delay e^{A t} B dt`
/// (the previous command, still applied for the first `delay`). Augmenting the
/// state with the previous command gives a fourth state; without delay
/// `gamma_delayed` is zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AmplifiedMechanics {
    /// State transition over one period.
    pub phi: Matrix3<f64>,
    /// Input gain over one period, per V of the new command.
    pub gamma: Vector3<f64>,
    /// Input gain over one period, per V of the previous command (zero without delay).
    pub gamma_delayed: Vector3<f64>,
}

impl AmplifiedMechanics {
    /// Discretises amplifier and mechanics of `p` for a period `ts`, without delay.
    pub fn zoh(p: &PlantParams, tau_s: f64, ts: f64) -> Self {
        Self::zoh_delayed(p, tau_s, ts, 0.0)
    }

    /// Discretises amplifier and mechanics of `p` for a period `ts`, the command
    /// taking effect `delay_s` (clamped to `[0, ts]`) after the sampling instant.
    pub fn zoh_delayed(p: &PlantParams, tau_s: f64, ts: f64, delay_s: f64) -> Self {
        let (m, c, k, t) = (p.mass_kg, p.damping_n_s_per_m, p.stiffness_n_per_m, p.transformer_ratio_n_per_v);
        #[rustfmt::skip]
        let aug = Matrix4::new(
            0.0,    1.0,    0.0,        0.0,
            -k / m, -c / m, t / m,      0.0,
            0.0,    0.0,    -1.0 / tau_s, 1.0 / tau_s,
            0.0,    0.0,    0.0,        0.0,
        );
        let delay = delay_s.clamp(0.0, ts);
        let e = expm(&(aug * ts));
        let phi = Matrix3::from_fn(|i, j| e[(i, j)]);
        if delay == 0.0 {
            return Self { phi, gamma: Vector3::new(e[(0, 3)], e[(1, 3)], e[(2, 3)]), gamma_delayed: Vector3::zeros() };
        }
        let late = expm(&(aug * (ts - delay)));
        let early = expm(&(aug * delay));
        let late_phi = Matrix3::from_fn(|i, j| late[(i, j)]);
        Self {
            phi,
            gamma: Vector3::new(late[(0, 3)], late[(1, 3)], late[(2, 3)]),
            gamma_delayed: late_phi * Vector3::new(early[(0, 3)], early[(1, 3)], early[(2, 3)]),
        }
    }

    /// Whether the command is delayed (`gamma_delayed` not zero).
    pub fn is_delayed(&self) -> bool {
        self.gamma_delayed.iter().any(|g| *g != 0.0)
    }

    /// Transfer function from command to position with the delay:
    /// `(z n(z) + n_d(z)) / (z den(z))`, `n` and `n_d` the numerators of `gamma`
    /// and `gamma_delayed` (den monic degree 4, num degree 3; descending powers).
    /// Without delay it is [`AmplifiedMechanics::position_tf`] times `z / z`.
    pub fn delayed_position_tf(&self) -> ([f64; 4], [f64; 5]) {
        self.delayed_state_tf(0)
    }

    /// As [`AmplifiedMechanics::delayed_position_tf`], to state component `index`.
    pub fn delayed_state_tf(&self, index: usize) -> ([f64; 4], [f64; 5]) {
        let den = charpoly3(&self.phi);
        let n = self.input_numerator(index, &self.gamma);
        let nd = self.input_numerator(index, &self.gamma_delayed);
        ([n[0], n[1] + nd[0], n[2] + nd[1], nd[2]], [den[0], den[1], den[2], den[3], 0.0])
    }

    /// Transfer function from command to position (den monic degree 3, num degree 2).
    pub fn position_tf(&self) -> ([f64; 3], [f64; 4]) {
        self.state_tf(0)
    }

    /// Numerator of `c^T (zI - phi_m)^{-1} b` for the 2x2 mechanical block
    /// `phi_m` and an input vector `b` (descending powers, degree 1).
    pub fn mechanical_numerator(&self, b: &Vector2<f64>) -> [f64; 2] {
        // c^T adj(zI - phi) b with c = [1, 0]: adj row 0 = [z - p11, p01].
        let p = &self.phi;
        [b[0], -p[(1, 1)] * b[0] + p[(0, 1)] * b[1]]
    }

    /// Transfer function from command to the sampled amplifier voltage.
    pub fn voltage_tf(&self) -> ([f64; 3], [f64; 4]) {
        self.state_tf(2)
    }

    /// Transfer function from command to state component `index`:
    /// num = det(zI - phi + gamma e_index^T) - det(zI - phi).
    fn state_tf(&self, index: usize) -> ([f64; 3], [f64; 4]) {
        (self.input_numerator(index, &self.gamma), charpoly3(&self.phi))
    }

    /// Numerator of `e_index^T (zI - phi)^{-1} b` (descending powers, degree 2):
    /// `det(zI - phi + b e_index^T) - det(zI - phi)`.
    fn input_numerator(&self, index: usize, b: &Vector3<f64>) -> [f64; 3] {
        let den = charpoly3(&self.phi);
        let mut bc = Matrix3::zeros();
        for i in 0..3 {
            bc[(i, index)] = b[i];
        }
        let d2 = charpoly3(&(self.phi - bc));
        [d2[1] - den[1], d2[2] - den[2], d2[3] - den[3]]
    }
}

/// Matrix exponential by scaling and squaring with a degree-16 Taylor series
/// (ample for the small, well-scaled matrices here; tested against known cases).
pub fn expm<const D: usize>(a: &SMatrix<f64, D, D>) -> SMatrix<f64, D, D> {
    let norm = a.iter().fold(0.0f64, |m, v| m.max(v.abs())) * D as f64;
    let mut squarings = 0u32;
    let mut scale = 1.0;
    while norm * scale > 0.5 && squarings < 60 {
        scale *= 0.5;
        squarings += 1;
    }
    let x = a * scale;
    let mut term = SMatrix::<f64, D, D>::identity();
    let mut sum = term;
    for k in 1..=16 {
        term = term * x / k as f64;
        sum += term;
    }
    for _ in 0..squarings {
        sum = sum * sum;
    }
    sum
}

/// Characteristic polynomial `det(zI - a)` of a 2x2 matrix, descending powers.
fn charpoly2(a: &Matrix2<f64>) -> [f64; 3] {
    [1.0, -a.trace(), a.determinant()]
}

/// Characteristic polynomial `det(zI - a)` of a 3x3 matrix, descending powers.
fn charpoly3(a: &Matrix3<f64>) -> [f64; 4] {
    let minors = a[(0, 0)] * a[(1, 1)] - a[(0, 1)] * a[(1, 0)] + a[(0, 0)] * a[(2, 2)] - a[(0, 2)] * a[(2, 0)]
        + a[(1, 1)] * a[(2, 2)]
        - a[(1, 2)] * a[(2, 1)];
    [1.0, -a.trace(), minors, -a.determinant()]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rig() -> PlantParams {
        crate::params::REFERENCE_PLANT
    }

    #[test]
    fn expm_of_a_rotation_and_a_decay() {
        let w = 3.0;
        let e = expm(&Matrix2::new(0.0, w, -w, 0.0));
        assert!((e[(0, 0)] - w.cos()).abs() < 1e-12 && (e[(0, 1)] - w.sin()).abs() < 1e-12);
        let e = expm(&Matrix2::new(-50.0, 0.0, 0.0, -0.1));
        assert!((e[(0, 0)] - (-50.0f64).exp()).abs() < 1e-15 && (e[(1, 1)] - (-0.1f64).exp()).abs() < 1e-12);
    }

    #[test]
    fn static_gain_is_t_over_k() {
        let mech = Mechanics::zoh(&rig(), 1e-4);
        let (num, den) = mech.position_tf();
        let dc = (num[0] + num[1]) / (den[0] + den[1] + den[2]);
        assert!((dc - 7.0 / 13.3e6).abs() < 1e-12 * 1e6, "{dc}");
        let amp = AmplifiedMechanics::zoh(&rig(), 20e-6, 1e-4);
        let (num, den) = amp.position_tf();
        let dc = num.iter().sum::<f64>() / den.iter().sum::<f64>();
        assert!((dc / (7.0 / 13.3e6) - 1.0).abs() < 1e-6, "{dc}");
        let (num, den) = amp.voltage_tf();
        let dc = num.iter().sum::<f64>() / den.iter().sum::<f64>();
        assert!((dc - 1.0).abs() < 1e-6, "{dc}");
    }

    #[test]
    fn sampled_resonance_aliases_near_dc() {
        // The ~10 kHz mode sampled at 10 kHz: poles near |z| = exp(-zeta w Ts) ~ 0.73,
        // angle near 0 (paper-notes item 4).
        let mech = Mechanics::zoh(&rig(), 1e-4);
        let (_, den) = mech.position_tf();
        let disc = den[1] * den[1] - 4.0 * den[2];
        let modulus = den[2].sqrt();
        assert!((modulus - 0.731).abs() < 0.01, "{modulus}");
        assert!(disc.abs() < 0.01);
    }
}
