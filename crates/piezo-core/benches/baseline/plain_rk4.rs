//! The baseline that issue 11 compares the simulator with: a plain classical
//! Runge-Kutta method on the four states `[x, x', v, v_h]` of the same plant
//! (eqs. (1)-(7) behind the amplifier, `v_h'` from the implicit law solved for
//! the sign of the drive), a fixed number of equal steps per period, no
//! reversal located, no error control: what a user could write in an
//! afternoon. Shared by `benches/kernel.rs` and `examples/plain_rk4.rs` (which
//! finds the steps per period it needs for 1 nm).

#![allow(dead_code)]

use piezo_core::params::RigParams;
use piezo_core::plant::quantise;

/// The plain RK4 of the rig without external force: state `[x, x', v, v_h]`.
#[derive(Debug, Clone, Copy)]
pub struct PlainRk4 {
    /// The state `[x, x', v, v_h]`.
    pub y: [f64; 4],
    inv_tau: f64,
    inv_m: f64,
    c: f64,
    k: f64,
    t: f64,
    cap: f64,
    alpha: f64,
    a: f64,
    bc: f64,
    ts: f64,
    rig: RigParams,
}

impl PlainRk4 {
    /// At rest at the rig's start (as `SimulatedRig::new`).
    pub fn new(rig: RigParams) -> Self {
        let p = rig.plant;
        let a = rig.amplifier;
        let v0 = a.voltage_min_v.max(0.0).min(a.voltage_max_v);
        Self {
            y: [p.transformer_ratio_n_per_v * v0 / p.stiffness_n_per_m, 0.0, v0, 0.0],
            inv_tau: 1.0 / a.time_constant_s,
            inv_m: 1.0 / p.mass_kg,
            c: p.damping_n_s_per_m,
            k: p.stiffness_n_per_m,
            t: p.transformer_ratio_n_per_v,
            cap: p.capacitance_f,
            alpha: p.hysteresis.alpha_per_v,
            a: p.hysteresis.a_f,
            bc: p.hysteresis.b_f + p.capacitance_f,
            ts: rig.sample_time_s,
            rig,
        }
    }

    #[inline(always)]
    fn rhs(&self, y: &[f64; 4], u: f64) -> [f64; 4] {
        let vd = (u - y[2]) * self.inv_tau;
        let r = self.cap * vd + self.t * y[1];
        let q = self.cap * (y[2] - y[3]) + self.t * y[0];
        let s = if r >= 0.0 { 1.0 } else { -1.0 };
        let den = self.bc + self.alpha * s * (self.a * y[3] - q);
        let xdd = (self.t * (y[2] - y[3]) - self.c * y[1] - self.k * y[0]) * self.inv_m;
        [y[1], xdd, vd, r / den]
    }

    /// One period with `command_v` (before the DAC) in `n` equal RK4 steps.
    #[inline]
    pub fn advance(&mut self, command_v: f64, n: u32) {
        let a = &self.rig.amplifier;
        let u = quantise(command_v, a.voltage_min_v, a.voltage_max_v, a.dac_bits);
        let h = self.ts / f64::from(n);
        let add =
            |a: &[f64; 4], k: &[f64; 4], s: f64| [a[0] + s * k[0], a[1] + s * k[1], a[2] + s * k[2], a[3] + s * k[3]];
        let mut y = self.y;
        for _ in 0..n {
            let k1 = self.rhs(&y, u);
            let k2 = self.rhs(&add(&y, &k1, 0.5 * h), u);
            let k3 = self.rhs(&add(&y, &k2, 0.5 * h), u);
            let k4 = self.rhs(&add(&y, &k3, h), u);
            for i in 0..4 {
                y[i] += h / 6.0 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]);
            }
        }
        self.y = y;
    }
}
