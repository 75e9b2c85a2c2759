//! Prototype (issue 11 item 4, not a scheme of the simulator): one closed-form
//! step per segment between reversals of the hysteresis. On a branch `v_h` is
//! linearised about the step's start (`v_h = v_h0 + U + c2 U^2`,
//! `U = (w - w0) / D0`, a fresh branch at every step start), the linear damped
//! oscillator driven by the amplifier's exponential and a constant is solved in
//! closed form (complex exponentials), and the response to the quadratic term
//! `-T c2 U_lin^2` is added in closed form (each mode `K e^{st}` by
//! `K e^{st} / P(s)`, the resonant one by `t e^{pt} / P'(p)`). Reversals are
//! checked on a grid (at least every `2 H / 3`, as the Taylor step) and located
//! by Newton's method on the closed-form drive. The end state: amplifier
//! exact, `v_h` by the full inversion of the branch.
//!
//! The step's length: to the end of the span or the next reversal, shortened
//! (the closed form kept, only its end evaluated again) while the branch's
//! estimate `|v_h(quadratic) - v_h(exact)| T min(h^2 / 2m, 1 / k_eff)` exceeds
//! the tolerance (1e-11 m, as `plant::STEP_TOLERANCE_M`). Checks of the drive
//! every `min(H / checks_per_H, 1 / |p|)` (`p` the oscillator's root), by
//! products with `e^{p dt}`; at a hit, the cubic through the drive and its
//! slope at the bracket's ends, then Newton's method on the closed form.
//! Force-free scenarios without loop delay only; no fallback (a prototype).
//!
//! `cargo run --release -p piezo-core --example exp_proto -- [scenario | hard] [fine n] [quadratic 0/1] [max step in H] [tol m] [checks per H]`
//! prints the largest difference to the fine solution at the period starts and
//! the work per period (`hard`: the force-free hard inputs of
//! `tests/accuracy.rs`); with `fine n = 0` only the prototype runs (for
//! `valgrind --tool=callgrind --toggle-collect='*proto_count*'`); with `TIME=1`
//! the wall time per period of the prototype, the `taylor` scheme and the plain
//! RK4 at 36 steps, interleaved (medians of 15 rounds). `SPC` scales the
//! `1 / |p|` bound of the checks' spacing (at most 1), `DBG=<period>` traces one
//! period's steps.
use piezo_core::config::Config;
use piezo_core::duhem::{Branch, Duhem};
use piezo_core::params::RigParams;
use piezo_core::plant::{quantise, ExternalForce, PlantState};

#[allow(missing_docs)]
#[path = "../tests/fine/mod.rs"]
mod fine;

#[allow(missing_docs)]
#[path = "../benches/baseline/plain_rk4.rs"]
mod plain_rk4;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Cx {
    re: f64,
    im: f64,
}

impl Cx {
    #[inline(always)]
    fn new(re: f64, im: f64) -> Self {
        Self { re, im }
    }
    #[inline(always)]
    fn mul(self, o: Cx) -> Cx {
        Cx::new(self.re * o.re - self.im * o.im, self.re * o.im + self.im * o.re)
    }
    #[inline(always)]
    fn scale(self, s: f64) -> Cx {
        Cx::new(self.re * s, self.im * s)
    }
    #[inline(always)]
    fn add(self, o: Cx) -> Cx {
        Cx::new(self.re + o.re, self.im + o.im)
    }
    #[inline(always)]
    fn div(self, o: Cx) -> Cx {
        let inv = 1.0 / (o.re * o.re + o.im * o.im);
        Cx::new((self.re * o.re + self.im * o.im) * inv, (self.im * o.re - self.re * o.im) * inv)
    }
    #[inline(always)]
    fn abs2(self) -> f64 {
        self.re * self.re + self.im * self.im
    }
}

/// `exp(z)` for `|z|` up to about 8: Taylor of degree 12 of `z / 16`, squared
/// four times.
#[inline(always)]
fn cexp(z: Cx) -> Cx {
    let s = z.scale(1.0 / 16.0);
    let mut e = Cx::new(1.0 / 479_001_600.0, 0.0);
    const INV_FACT: [f64; 12] = [
        1.0,
        1.0,
        0.5,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5040.0,
        1.0 / 40320.0,
        1.0 / 362_880.0,
        1.0 / 3_628_800.0,
        1.0 / 39_916_800.0,
    ];
    for k in (0..12).rev() {
        e = e.mul(s);
        e.re += INV_FACT[k];
    }
    for _ in 0..4 {
        e = e.mul(e);
    }
    e
}

/// `exp(z)` for `|z| <= 1e-3`: Taylor of degree 6.
#[inline(always)]
fn cexp_tiny(z: Cx) -> Cx {
    let mut e = Cx::new(1.0 / 720.0, 0.0);
    for f in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        e = e.mul(z);
        e.re += f;
    }
    e
}

/// Where `r` crosses zero between `(0, r0)` and `(len, r1)`, as a fraction of
/// `len`, from the cubic through both values and slopes (as the simulator's).
#[inline(always)]
fn crossing(r0: f64, d0: f64, r1: f64, d1: f64, len: f64) -> f64 {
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
        th -= f / df;
        if !(0.0..=1.0).contains(&th) {
            return linear;
        }
    }
    th
}

/// `exp(z)` for `|z| <= 1`: [`cexp_small`] of `z / 4` squared twice.
#[inline(always)]
fn cexp_unit(z: Cx) -> Cx {
    let e = cexp_small(z.scale(0.25));
    let e = e.mul(e);
    e.mul(e)
}

/// `exp(z)` for `|z| <= 0.4`: Taylor of degree 11 (relative error below 1e-15).
#[inline(always)]
fn cexp_small(z: Cx) -> Cx {
    const INV_FACT: [f64; 11] = [
        1.0,
        1.0,
        0.5,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5040.0,
        1.0 / 40320.0,
        1.0 / 362_880.0,
        1.0 / 3_628_800.0,
    ];
    let mut e = Cx::new(1.0 / 39_916_800.0, 0.0);
    for k in (0..11).rev() {
        e = e.mul(z);
        e.re += INV_FACT[k];
    }
    e
}

/// `exp(x)` for `x <= 0` (as the simulator's `decay_long`): the [5/5] Pade of
/// `x / 32` squared five times for `-x < 3.2`, else `libm::exp`.
#[inline(always)]
fn rexp(x: f64) -> f64 {
    let x = -x;
    let pade = |x: f64| {
        let x2 = x * x;
        let even = 1.0 + x2 * (1.0 / 9.0 + x2 * (1.0 / 1008.0));
        let odd = x * (0.5 + x2 * (1.0 / 72.0 + x2 * (1.0 / 30240.0)));
        (even - odd) / (even + odd)
    };
    if x < 0.1 {
        pade(x)
    } else if x < 3.2 {
        let mut y = pade(x * (1.0 / 32.0));
        for _ in 0..5 {
            y *= y;
        }
        y
    } else {
        libm::exp(-x)
    }
}

/// `Re(a b)`.
#[inline(always)]
fn re_mul(a: Cx, b: Cx) -> f64 {
    a.re * b.re - a.im * b.im
}

struct Proto {
    rig: RigParams,
    duhem: Duhem,
    state: PlantState,
    dir: f64,
    just_reversed: bool,
    lam: f64,
    unit: f64,
    floor: f64,
    quadratic: bool,
    max_units: f64,
    tol: f64,
    checks_per_unit: f64,
    checks: u64,
    ill_posed: bool,
    iters: u64,
    spc: f64,
    debug: bool,
    newton_evals: u64,
    steps: u64,
    reversals: u64,
    fallbacks: u64,
    worst_branch: f64,
}

/// The closed form of one step from its start (local time `t`).
struct Closed {
    lam: f64,
    p: Cx,
    c0: f64,
    ca: f64,
    caa: f64,
    cs: f64,
    z: Cx,
    kpa: Cx,
    k2p: Cx,
    kres: Cx,
    // Derivative coefficients.
    zp: Cx,
    kpa_d: Cx,
    k2p_d: Cx,
    // Drive r = ra ea + raa ea^2 + rs |e|^2 + Re(rz e) + ea Re(rpa e) + Re(r2p e^2) + t Re(rt e),
    // and its slope (the `d` coefficients).
    ra: f64,
    raa: f64,
    rs: f64,
    rz: Cx,
    rpa: Cx,
    r2p: Cx,
    rt: Cx,
    dz: Cx,
    dpa: Cx,
    d2p: Cx,
    dt: Cx,
}

impl Closed {
    /// `(x, x')` at `t` from `ea = e^{-lam t}` and `e = e^{pt}`.
    #[inline(always)]
    fn at(&self, t: f64, ea: f64, e: Cx) -> (f64, f64) {
        let e2 = e.mul(e);
        let es = e.abs2();
        let eea = e.scale(ea);
        let eaa = ea * ea;
        let x = self.c0
            + self.ca * ea
            + self.caa * eaa
            + self.cs * es
            + self.z.mul(e).re
            + self.kpa.mul(eea).re
            + self.k2p.mul(e2).re
            + t * self.kres.mul(e).re;
        let xd = -self.lam * self.ca * ea - 2.0 * self.lam * self.caa * eaa
            + 2.0 * self.p.re * self.cs * es
            + self.zp.mul(e).re
            + self.kpa_d.mul(eea).re
            + self.k2p_d.mul(e2).re
            + self.kres.mul(e.add(self.p.mul(e).scale(t))).re;
        (x, xd)
    }
    /// The drive at `t` from `ea = e^{-lam t}` and `e = e^{pt}`.
    #[inline(always)]
    fn drive(&self, t: f64, ea: f64, e: Cx) -> f64 {
        let e2 = e.mul(e);
        (self.ra * ea + self.raa * (ea * ea))
            + (self.rs * e.abs2() + re_mul(self.rz, e))
            + (ea * re_mul(self.rpa, e) + re_mul(self.r2p, e2))
            + t * re_mul(self.rt, e)
    }

    /// The drive and its slope at `t`.
    #[inline(always)]
    fn drive_and_slope(&self, t: f64, ea: f64, e: Cx) -> (f64, f64) {
        let e2 = e.mul(e);
        let (eaa, es) = (ea * ea, e.abs2());
        let r = (self.ra * ea + self.raa * eaa)
            + (self.rs * es + re_mul(self.rz, e))
            + (ea * re_mul(self.rpa, e) + re_mul(self.r2p, e2))
            + t * re_mul(self.rt, e);
        let lam = self.lam;
        let d = (-lam * self.ra * ea - 2.0 * lam * self.raa * eaa)
            + (2.0 * self.p.re * self.rs * es + re_mul(self.dz, e))
            + (ea * re_mul(self.dpa, e) + re_mul(self.d2p, e2))
            + t * re_mul(self.dt, e);
        (r, d)
    }
}

impl Proto {
    fn new(rig: RigParams, quadratic: bool, max_units: f64) -> Self {
        let p = rig.plant;
        let a = rig.amplifier;
        let v0 = a.voltage_min_v.max(0.0).min(a.voltage_max_v);
        let state = PlantState {
            x_m: p.transformer_ratio_n_per_v * v0 / p.stiffness_n_per_m,
            v_m_per_s: 0.0,
            voltage_v: v0,
            v_h_v: 0.0,
        };
        Self {
            rig,
            duhem: Duhem {
                params: p.hysteresis,
                capacitance_f: p.capacitance_f,
                transformer_ratio_n_per_v: p.transformer_ratio_n_per_v,
            },
            state,
            dir: 1.0,
            just_reversed: false,
            lam: 1.0 / a.time_constant_s,
            unit: rig.sample_time_s / f64::from(rig.simulator.substeps),
            floor: 1.0e-9 * p.capacitance_f * (a.voltage_max_v - a.voltage_min_v) / rig.sample_time_s,
            quadratic,
            max_units,
            tol: std::env::args().nth(5).and_then(|s| s.parse().ok()).unwrap_or(1e-11),
            checks_per_unit: std::env::args().nth(6).and_then(|s| s.parse().ok()).unwrap_or(1.5),
            checks: 0,
            ill_posed: false,
            iters: 0,
            spc: std::env::var("SPC").ok().and_then(|s| s.parse::<f64>().ok()).unwrap_or(1.0).min(1.0),
            debug: false,
            newton_evals: 0,
            steps: 0,
            reversals: 0,
            fallbacks: 0,
            worst_branch: 0.0,
        }
    }

    #[inline(always)]
    fn drive(&self, s: &PlantState, u: f64) -> f64 {
        let p = &self.rig.plant;
        p.capacitance_f * (u - s.voltage_v) * self.lam + p.transformer_ratio_n_per_v * s.v_m_per_s
    }

    /// The closed form from `s` on `branch` under `u`.
    #[inline(never)]
    fn closed(&self, s: &PlantState, branch: &Branch, u: f64) -> Closed {
        let p = &self.rig.plant;
        let (m, c, k, tr, cap) =
            (p.mass_kg, p.damping_n_s_per_m, p.stiffness_n_per_m, p.transformer_ratio_n_per_v, p.capacitance_f);
        let lam = self.lam;
        let (w0, vh0, inv_d, c2) = branch.quadratic();
        let kappa = tr * inv_d;
        let ke = k + tr * kappa;
        let sigma = -0.5 * c / m;
        let om2 = ke / m - sigma * sigma;
        let om = om2.sqrt();
        let pp = Cx::new(sigma, om);
        let poly = |z: Cx| z.mul(z).scale(m).add(z.scale(c)).add(Cx::new(ke, 0.0));
        let polr = |x: f64| m * x * x + c * x + ke;
        let dv = s.voltage_v - u;
        let g = tr - kappa * cap;
        let a0 = g * u - tr * vh0 + kappa * w0;
        let a1 = g * dv;
        let x0 = a0 / ke;
        let x1 = a1 / polr(-lam);
        let al = s.x_m - x0 - x1;
        let be = (s.v_m_per_s + lam * x1 - sigma * al) / om;
        let mut z = Cx::new(al, -be);
        let (mut c0, mut ca, mut caa, mut cs) = (x0, x1, 0.0, 0.0);
        let (mut kpa, mut k2p, mut kres) = (Cx::new(0.0, 0.0), Cx::new(0.0, 0.0), Cx::new(0.0, 0.0));
        if self.quadratic {
            let u0 = (cap * u + tr * x0 - w0) * inv_d;
            let ua = (cap * dv + tr * x1) * inv_d;
            let zu = z.scale(tr * inv_d);
            let q = -tr * c2;
            let qc = q * u0 * u0 / ke;
            let qa = q * 2.0 * u0 * ua / polr(-lam);
            let qaa = q * ua * ua / polr(-2.0 * lam);
            let qs = q * 0.5 * zu.abs2() / polr(2.0 * sigma);
            let pl = Cx::new(sigma - lam, om);
            kpa = zu.scale(q * 2.0 * ua).div(poly(pl));
            let p2 = pp.scale(2.0);
            k2p = zu.mul(zu).scale(q * 0.5).div(poly(p2));
            // P'(p) = 2 m p + c = i 2 m om.
            kres = zu.scale(q * 2.0 * u0).div(Cx::new(0.0, 2.0 * m * om));
            let xq0 = qc + qa + qaa + qs + kpa.re + k2p.re;
            let xqd0 = -lam * qa - 2.0 * lam * qaa + 2.0 * sigma * qs + kpa.mul(pl).re + k2p.mul(p2).re + kres.re;
            let ah = -xq0;
            let bh = (-xqd0 - sigma * ah) / om;
            z = z.add(Cx::new(ah, -bh));
            c0 += qc;
            ca += qa;
            caa = qaa;
            cs = qs;
        }
        let pl = Cx::new(sigma - lam, om);
        let zp = z.mul(pp);
        let kpa_d = kpa.mul(pl);
        let k2p_d = k2p.mul(pp.scale(2.0));
        let ra = -cap * lam * dv - tr * lam * ca;
        let raa = -2.0 * tr * lam * caa;
        let rs = 2.0 * tr * sigma * cs;
        let rz = zp.add(kres).scale(tr);
        let rpa = kpa_d.scale(tr);
        let r2p = k2p_d.scale(tr);
        let rt = kres.mul(pp).scale(tr);
        Closed {
            lam,
            p: pp,
            c0,
            ca,
            caa,
            cs,
            z,
            kpa,
            k2p,
            kres,
            zp,
            kpa_d,
            k2p_d,
            ra,
            raa,
            rs,
            rz,
            rpa,
            r2p,
            rt,
            dz: rz.mul(pp).add(rt),
            dpa: rpa.mul(pl),
            d2p: r2p.mul(pp.scale(2.0)),
            dt: rt.mul(pp),
        }
    }

    /// One step of at most `remaining` s; returns its length and whether it ended at a reversal.
    #[inline(always)]
    fn step(&mut self, branch: &Branch, u: f64, remaining: f64, watch: bool) -> (f64, bool) {
        let s = self.state;
        let cl = self.closed(&s, branch, u);
        let mut h = remaining.min(self.max_units * self.unit);
        let mut reversal = false;
        // e^{pt} and e^{-lam t} at the step's end, where known.
        let mut end: Option<(Cx, f64)> = None;
        if watch {
            let dir = branch.sign();
            // Checks at least every unit / checks_per_unit, and |p dt| <= spc (<= 1).
            let spacing = (self.unit / self.checks_per_unit).min(self.spc / cl.p.abs2().sqrt());
            let c = h / spacing;
            let n = ((c as u32 + u32::from(((c as u32) as f64) < c)).clamp(1, 4096)) as f64;
            let dt = h / n;
            let ed = cexp_unit(cl.p.scale(dt));
            let ead = rexp(-self.lam * dt);
            let (mut e, mut ea) = (Cx::new(1.0, 0.0), 1.0);
            let mut lo = 0.0;
            let mut g_lo = cl.drive(0.0, 1.0, e) * dir;
            let mut i = 1.0;
            while i <= n {
                let e1 = e.mul(ed);
                let ea1 = ea * ead;
                let t1 = dt * i;
                let g1 = cl.drive(t1, ea1, e1) * dir;
                if g1 < -self.floor {
                    if self.debug {
                        eprintln!(
                            "    hit i {i} n {n} dt {dt:.4e} g_lo {g_lo:.4e} g1 {g1:.4e} |p| {:.4e} ed {:?}",
                            cl.p.abs2().sqrt(),
                            ed
                        );
                    }
                    // Newton inside [lo, t1] from the secant's point.
                    let (mut a, mut b) = (lo, t1);
                    let mut tt = a;
                    let (mut et, mut eat) = (e, ea);
                    // Right after a reversal the sign of the drive at the
                    // start is rounding: the zero sought is the next one.
                    let fresh = lo == 0.0 && self.just_reversed;
                    if g_lo > 0.0 || fresh {
                        // The start: the root of the cubic through the drive
                        // and its slope at both ends of the bracket.
                        tt = if fresh {
                            0.5 * b
                        } else {
                            let (_, s0) = cl.drive_and_slope(lo, ea, e);
                            let (_, s1) = cl.drive_and_slope(t1, ea1, e1);
                            lo + dt * crossing(g_lo, s0 * dir, g1, s1 * dir, dt)
                        };
                        let mut from: Option<f64> = None;
                        for _ in 0..30 {
                            match from {
                                Some(t_prev) if (cl.p.abs2() * (tt - t_prev) * (tt - t_prev)) < 1.0e-6 => {
                                    let d = tt - t_prev;
                                    et = et.mul(cexp_tiny(cl.p.scale(d)));
                                    eat *= rexp(-self.lam * d);
                                }
                                _ => {
                                    et = e.mul(cexp_unit(cl.p.scale(tt - lo)));
                                    eat = ea * rexp(-self.lam * (tt - lo));
                                }
                            }
                            from = Some(tt);
                            let (gc, sc) = cl.drive_and_slope(tt, eat, et);
                            self.iters += 1;
                            let (gc, sc) = (gc * dir, sc * dir);
                            if gc > 0.0 {
                                a = tt;
                            } else {
                                b = tt;
                            }
                            if gc == 0.0 {
                                break;
                            }
                            if self.debug {
                                eprintln!("    newton a {a:.6e} b {b:.6e} tt {tt:.9e} g {gc:.4e} s {sc:.4e} (lo {lo:.4e} g_lo {g_lo:.4e} t1 {t1:.4e} g1 {g1:.4e})");
                            }
                            let mut next = tt - gc / sc;
                            if !(next > a && next < b) {
                                next = 0.5 * (a + b);
                            }
                            let d = next - tt;
                            if cl.p.abs2() * d * d < 1.0e-12 {
                                // Quadratic convergence: `next` is at rounding.
                                et = et.mul(cexp_tiny(cl.p.scale(d)));
                                eat *= rexp(-self.lam * d);
                                tt = next;
                                break;
                            }
                            if b - a <= 1e-13 * h {
                                break;
                            }
                            tt = next;
                        }
                    }
                    self.newton_evals += 1;
                    h = tt;
                    end = Some((et, eat));
                    reversal = true;
                    break;
                }
                lo = t1;
                g_lo = g1;
                e = e1;
                ea = ea1;
                i += 1.0;
            }
            if !reversal {
                end = Some((e, ea));
            }
            self.checks += n as u64;
        }
        let p = &self.rig.plant;
        let (w0, vh0, inv_d, c2) = branch.quadratic();
        let ke = p.stiffness_n_per_m + p.transformer_ratio_n_per_v * p.transformer_ratio_n_per_v * inv_d;
        let mut tries = 0;
        let (x, xd, v, v_h) = loop {
            let (e, ea) = end.take().unwrap_or_else(|| (cexp(cl.p.scale(h)), rexp(-self.lam * h)));
            let (x, xd) = cl.at(h, ea, e);
            let v = u + (s.voltage_v - u) * ea;
            let w = p.capacitance_f * v + p.transformer_ratio_n_per_v * x;
            let v_h = branch.v_h(w);
            let ue = (w - w0) * inv_d;
            let berr = (vh0 + ue + c2 * ue * ue - v_h).abs();
            let est = berr * p.transformer_ratio_n_per_v * (0.5 * h * h / p.mass_kg).min(1.0 / ke);
            if est <= self.tol || tries >= 8 {
                if berr > self.worst_branch {
                    self.worst_branch = berr;
                }
                break (x, xd, v, v_h);
            }
            tries += 1;
            self.fallbacks += 1;
            h *= (0.9 * libm::cbrt(self.tol / est)).clamp(0.1, 0.9);
            reversal = false;
        };
        self.state = PlantState { x_m: x, v_m_per_s: xd, voltage_v: v, v_h_v: v_h };
        self.steps += 1;
        (h, reversal)
    }

    fn advance(&mut self, command_v: f64) {
        let a = self.rig.amplifier;
        let u = quantise(command_v, a.voltage_min_v, a.voltage_max_v, a.dac_bits);
        let ts = self.rig.sample_time_s;
        let mut t = 0.0;
        let mut zero = 0;
        while ts - t > 1e-9 * self.unit {
            let s = self.state;
            let r0 = self.drive(&s, u);
            let dir = if self.just_reversed || r0 == 0.0 {
                self.dir
            } else if r0 > 0.0 {
                1.0
            } else {
                -1.0
            };
            let p = &self.rig.plant;
            let w = p.capacitance_f * s.voltage_v + p.transformer_ratio_n_per_v * s.x_m;
            let Ok(branch) = self.duhem.branch(s.v_h_v, w, dir) else {
                self.ill_posed = true;
                return;
            };
            let rem = ts - t;
            let (h, rev) = self.step(&branch, u, rem, zero < 2);
            if self.debug {
                eprintln!("  t {:.4e} h {:.4e} rev {rev} dir {dir} r0 {r0:.4e} x {:.6e}", t, h, self.state.x_m);
            }
            t += h;
            self.dir = dir;
            if rev {
                self.reversals += 1;
                self.dir = -dir;
                self.just_reversed = true;
                zero = if h < 1e-6 * self.unit { zero + 1 } else { 0 };
            } else {
                self.just_reversed = false;
                zero = 0;
            }
        }
    }
}

#[inline(never)]
fn proto_count(p: &mut Proto, commands: &[f64]) -> f64 {
    for &c in commands {
        p.advance(c);
    }
    p.state.x_m
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = Config::default_config()?;
    let name = std::env::args().nth(1).unwrap_or_else(|| "e3_closed_loop_compensated".into());
    let n: usize = std::env::args().nth(2).map(|s| s.parse()).transpose()?.unwrap_or(640);
    let quadratic = std::env::args().nth(3).map_or(true, |s| s != "0");
    let max_units: f64 = std::env::args().nth(4).map(|s| s.parse()).transpose()?.unwrap_or(1.0e9);
    if name == "hard" {
        return hard(n);
    }
    let sc = cfg.scenario(&name)?.scenario();
    let rig = cfg.rig_params();
    assert_eq!(rig.delay_s, 0.0, "prototype: no loop delay");
    assert!(matches!(sc.external_force, ExternalForce::None), "prototype: no external force");
    let mut commands = Vec::new();
    piezo_core::scenario::run(rig, cfg.kernel_params(), &sc, |r| commands.push(r.voltage_command_v))?;
    let mut proto = Proto::new(rig, quadratic, max_units);
    if std::env::var("TIME").is_ok() {
        // Interleaved medians: the prototype, the taylor scheme, the plain RK4 at 36 steps.
        let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
        let np = commands.len() as f64;
        let mut sink = 0.0;
        for _ in 0..15 {
            let mut pr = Proto::new(rig, quadratic, max_units);
            let t0 = std::time::Instant::now();
            sink += proto_count(&mut pr, &commands);
            a.push(t0.elapsed().as_secs_f64() / np * 1e9);
            let mut r2 = rig;
            r2.simulator.scheme = piezo_core::params::Scheme::Taylor;
            let mut sim = piezo_core::plant::SimulatedRig::new(r2, sc.external_force, 0)?;
            let t0 = std::time::Instant::now();
            for &u in &commands {
                sim.advance(u)?;
            }
            b.push(t0.elapsed().as_secs_f64() / np * 1e9);
            sink += sim.state().x_m;
            let mut pl = plain_rk4::PlainRk4::new(rig);
            let t0 = std::time::Instant::now();
            for &u in &commands {
                pl.advance(u, 36);
            }
            c.push(t0.elapsed().as_secs_f64() / np * 1e9);
            sink += pl.y[0];
        }
        let med = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let (a, b, c) = (med(&mut a), med(&mut b), med(&mut c));
        println!(
            "ns/period: proto {a:.0} taylor {b:.0} plain_rk4 {c:.0}; ratios proto {:.3} taylor {:.3} ({sink:.3e})",
            a / c,
            b / c
        );
        return Ok(());
    }
    if n == 0 {
        let x = proto_count(&mut proto, &commands);
        println!("{} periods, x {x}", commands.len());
    } else {
        let mut f = fine::Fine::new(rig, sc.external_force);
        let mut worst = 0.0f64;
        let mut at = 0;
        for (i, &u) in commands.iter().enumerate() {
            let d = (f.y[0] - proto.state.x_m).abs();
            if d > worst {
                worst = d;
                at = i;
            }
            f.advance(u, n).map_err(|e| format!("fine ill-posed at {}", e.time_s))?;
            proto.debug = std::env::var("DBG").ok().and_then(|s| s.parse::<usize>().ok()) == Some(i);
            if proto.debug {
                eprintln!("period {i}: u {u} diff {:.4e}", d);
            }
            proto.advance(u);
        }
        println!("{name}: max |x - x_fine| = {:.4} nm (period {at}), fine {n}", worst * 1e9);
    }
    let np = commands.len() as f64;
    println!(
        "steps {:.3}, checks {:.2}, newton iterations {:.2}, reversals {:.3}, fallbacks {:.3} per period; worst |branch quadratic - exact| {:.3e} V",
        proto.steps as f64 / np,
        proto.checks as f64 / np,
        proto.iters as f64 / np,
        proto.reversals as f64 / np,
        proto.fallbacks as f64 / np,
        proto.worst_branch
    );
    Ok(())
}

/// The force-free hard inputs of `tests/accuracy.rs` against the fine solution at `n` steps.
fn hard(n: usize) -> Result<(), Box<dyn std::error::Error>> {
    let cfg = Config::default_config()?;
    let bipolar = piezo_core::config::DEFAULT_CONFIG_TOML.replace("voltage_min_v = 0.0", "voltage_min_v = -30.0");
    let (rig, bip) = (cfg.rig_params(), Config::from_toml_str(&bipolar)?.rig_params());
    let step = |from: f64, to: f64, hold: usize, after: usize| {
        let mut c = vec![from; hold];
        c.extend(std::iter::repeat(to).take(after));
        c
    };
    let noise = |mean: f64, spread: f64, n: usize, seed: u64| {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                mean + spread * ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0
            })
            .collect::<Vec<f64>>()
    };
    let cases: Vec<(&str, RigParams, Vec<f64>)> = vec![
        ("0 -> 44 V in one period", rig, step(0.0, 44.0, 5, 60)),
        ("0 -> 30 V -> 0 V", rig, [step(0.0, 30.0, 5, 40), vec![0.0; 40]].concat()),
        ("bipolar 20 -> -30 V", bip, [step(0.0, 20.0, 2, 40), vec![-30.0; 40]].concat()),
        ("bipolar -30 -> 150 V", bip, step(-30.0, 150.0, 5, 40)),
        ("0 -> 150 V", rig, step(0.0, 150.0, 5, 40)),
        ("slew 1e6 V/s from rest to 150 V", rig, (0..10).map(|i| 100.0 * f64::from(i)).collect()),
        (
            "slew 1e6 V/s, 20 <-> 60 V",
            bip,
            [vec![20.0; 5], (0..60).map(|i| if i % 2 == 0 { 60.0 } else { 20.0 }).collect()].concat(),
        ),
        ("noise 50 +- 10 V up to Nyquist", rig, noise(50.0, 10.0, 300, 7)),
        ("noise 60 +- 25 V up to Nyquist", bip, noise(60.0, 25.0, 300, 11)),
    ];
    for (name, rig, commands) in cases {
        let mut f = fine::Fine::new(rig, ExternalForce::None);
        let mut p = Proto::new(rig, true, 1.0e9);
        if let Some(c) = std::env::var("CPU").ok().and_then(|s| s.parse().ok()) {
            p.checks_per_unit = c;
        }
        let (mut worst, mut fine_ill, mut proto_ill) = (0.0f64, None, None);
        for (i, &u) in commands.iter().enumerate() {
            worst = worst.max((f.y[0] - p.state.x_m).abs());
            if f.advance(u, n).is_err() {
                fine_ill = Some(i);
            }
            p.advance(u);
            if p.ill_posed {
                proto_ill = Some(i);
            }
            if fine_ill.is_some() || proto_ill.is_some() {
                break;
            }
        }
        let np = commands.len() as f64;
        println!(
            "{name:34} {:.4} nm, ill-posed {fine_ill:?} / {proto_ill:?}; steps {:.2}, reversals {:.2} per period",
            worst * 1e9,
            p.steps as f64 / np,
            p.reversals as f64 / np
        );
    }
    Ok(())
}
