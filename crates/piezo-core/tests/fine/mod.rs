//! The independent fine solution of the model (eqs. (1)-(7) behind the
//! amplifier) that the simulator is checked against: a classical Runge-Kutta
//! method on all four states (`v_h'` from the implicit law solved for its
//! direction), every reversal of the drive located by bisection, every jump of
//! the force stepped to. Shared by `tests/accuracy.rs` and
//! `examples/fine_replay.rs`; nothing here comes from the simulator.

#![allow(dead_code)]

use piezo_core::params::RigParams;
use piezo_core::plant::{quantise, ExternalForce};
use piezo_core::reference::Reference;

/// The fine solution: state `[x, x', v, v_h]` and the direction of the
/// hysteresis branch.
pub struct Fine {
    rig: RigParams,
    env: ExternalForce,
    /// The state `[x, x', v, v_h]`.
    pub y: [f64; 4],
    dir: f64,
    t: f64,
}

/// Where the fine solution found the model ill-posed: the coefficient of
/// `v_h'` for the new direction is not positive at a reversal.
#[derive(Debug)]
pub struct IllPosed {
    /// Where, in s.
    pub time_s: f64,
}

impl Fine {
    pub fn new(rig: RigParams, env: ExternalForce) -> Self {
        let a = rig.amplifier;
        let v0 = a.voltage_min_v.max(0.0).min(a.voltage_max_v);
        let x0 = (rig.plant.transformer_ratio_n_per_v * v0 - env.force_n(0.0, 0.0)) / rig.plant.stiffness_n_per_m;
        Self { rig, env, y: [x0, 0.0, v0, 0.0], dir: 1.0, t: 0.0 }
    }

    /// The coefficient of `v_h'` in `C v' + T x' = v_h' [b + C + alpha dir (a v_h - q)]`.
    fn coefficient(&self, y: &[f64; 4], dir: f64) -> f64 {
        let p = &self.rig.plant;
        let h = &p.hysteresis;
        let q = p.capacitance_f * (y[2] - y[3]) + p.transformer_ratio_n_per_v * y[0];
        h.b_f + p.capacitance_f + h.alpha_per_v * dir * (h.a_f * y[3] - q)
    }

    fn drive(&self, y: &[f64; 4], u: f64) -> f64 {
        let p = &self.rig.plant;
        p.capacitance_f * (u - y[2]) / self.rig.amplifier.time_constant_s + p.transformer_ratio_n_per_v * y[1]
    }

    fn rhs(&self, y: &[f64; 4], u: f64, t: f64, until: f64, dir: f64) -> [f64; 4] {
        let p = &self.rig.plant;
        let vd = (u - y[2]) / self.rig.amplifier.time_constant_s;
        let r = p.capacitance_f * vd + p.transformer_ratio_n_per_v * y[1];
        let f = self.env.force_n(t.min(until), y[0]);
        let xdd =
            (p.transformer_ratio_n_per_v * (y[2] - y[3]) - f - p.damping_n_s_per_m * y[1] - p.stiffness_n_per_m * y[0])
                / p.mass_kg;
        [y[1], xdd, vd, r / self.coefficient(y, dir)]
    }

    fn rk4(&self, y: &[f64; 4], t: f64, h: f64, u: f64, until: f64, dir: f64) -> [f64; 4] {
        let add =
            |a: &[f64; 4], k: &[f64; 4], s: f64| [a[0] + s * k[0], a[1] + s * k[1], a[2] + s * k[2], a[3] + s * k[3]];
        let k1 = self.rhs(y, u, t, until, dir);
        let k2 = self.rhs(&add(y, &k1, 0.5 * h), u, t + 0.5 * h, until, dir);
        let k3 = self.rhs(&add(y, &k2, 0.5 * h), u, t + 0.5 * h, until, dir);
        let k4 = self.rhs(&add(y, &k3, h), u, t + h, until, dir);
        let mut out = *y;
        for i in 0..4 {
            out[i] += h / 6.0 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]);
        }
        out
    }

    fn reverse(&mut self) -> Result<(), IllPosed> {
        if self.coefficient(&self.y, -self.dir) <= 0.0 {
            return Err(IllPosed { time_s: self.t });
        }
        self.dir = -self.dir;
        Ok(())
    }

    /// One fine step of length `h` ending before `until` (a jump of the force).
    fn step(&mut self, h: f64, u: f64, until: f64) -> Result<(), IllPosed> {
        let scale = 1e-9 * self.rig.plant.capacitance_f * 150.0 / self.rig.sample_time_s;
        if self.drive(&self.y, u) * self.dir < -scale {
            self.reverse()?;
        }
        let y1 = self.rk4(&self.y, self.t, h, u, until, self.dir);
        if self.drive(&y1, u) * self.dir < -scale {
            // Bisection for the crossing, then the rest on the other branch.
            let (mut lo, mut hi) = (0.0, 1.0);
            for _ in 0..48 {
                let mid = 0.5 * (lo + hi);
                let ym = self.rk4(&self.y, self.t, mid * h, u, until, self.dir);
                if self.drive(&ym, u) * self.dir < 0.0 {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            let h1 = hi * h;
            self.y = self.rk4(&self.y, self.t, h1, u, until, self.dir);
            self.t += h1;
            self.reverse()?;
            self.y = self.rk4(&self.y, self.t, h - h1, u, until, self.dir);
            self.t += h - h1;
        } else {
            self.y = y1;
            self.t += h;
        }
        Ok(())
    }

    /// One control period with command `command_v` (before the DAC).
    pub fn advance(&mut self, command_v: f64, n: usize) -> Result<(), IllPosed> {
        let a = self.rig.amplifier;
        let u = quantise(command_v, a.voltage_min_v, a.voltage_max_v, a.dac_bits);
        let ts = self.rig.sample_time_s;
        let t0 = self.t;
        let jump = match self.env {
            ExternalForce::Prescribed { force_n: Reference::Step { time_s, .. } }
                if time_s > t0 && time_s < t0 + ts =>
            {
                Some(time_s)
            }
            _ => None,
        };
        let h = ts / n as f64;
        for i in 0..n {
            let (a, b) = (t0 + h * i as f64, t0 + h * (i + 1) as f64);
            match jump {
                Some(tj) if tj > a && tj < b => {
                    let below = f64::from_bits(tj.to_bits() - 1);
                    self.step(tj - a, u, below)?;
                    self.t = tj;
                    self.step(b - tj, u, f64::INFINITY)?;
                }
                _ => self.step(h, u, f64::INFINITY)?,
            }
        }
        self.t = t0 + ts;
        Ok(())
    }
}
