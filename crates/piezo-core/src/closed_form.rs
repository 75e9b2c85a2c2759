//! The closed form of the mechanics over one step of `scheme = "exponential"`
//! (docs/simulator.md, "Scheme"): on a hysteresis branch linearised about the
//! step's start, `v_h = v_h0 + U + c2 U^2` with `U = (w - w0) / D0`, the
//! mechanics `m x'' + c x' + k x = T (v - v_h) - F` with the amplifier's
//! `v = u + (v0 - u) e^{-lam t}` are the damped oscillator
//! `m x'' + c x' + k_e x = A0 + A1 e^{-lam t} - T c2 U^2`, `k_e = k + T^2 / D0`.
//! Its linear part is solved exactly (`x_lin = X0 + X1 e^{-lam t} + Re(Z e^{pt})`,
//! `p = sigma + i omega` the root of `P(s) = m s^2 + c s + k_e`), and the
//! response to `-T c2 U_lin^2` is added exactly too: `U_lin^2` is a sum of the
//! modes `1, e^{-lam t}, e^{-2 lam t}, e^{2 sigma t}, e^{(p - lam) t}, e^{2pt}`
//! and `e^{pt}` (resonant: its response is `t e^{pt} / P'(p)`), each answered by
//! `K e^{st} / P(s)`, with a homogeneous part that keeps the start state. What
//! is left out is of third order in `U` (the branch's cubic term, and the
//! quadratic term's own effect on `U`), which the caller's estimate bounds.

use core::ops::{Add, Mul};

/// A complex number: nalgebra's (num-complex's) `Complex<f64>`, as in
/// `analysis.rs`; its `mul`, `add`, `scale` and `norm_sqr` are the textbook
/// forms. Division is [`div`], not the type's `/`.
pub(crate) type Cx = nalgebra::Complex<f64>;

/// `a / b` by the reciprocal of `|b|^2`: one division for both parts.
#[inline(always)]
pub(crate) fn div(a: Cx, b: Cx) -> Cx {
    let inv = 1.0 / (b.re * b.re + b.im * b.im);
    Cx::new((a.re * b.re + a.im * b.im) * inv, (a.im * b.re - a.re * b.im) * inv)
}

/// `Re(a b)`.
#[inline(always)]
fn re_mul(a: Cx, b: Cx) -> f64 {
    a.re * b.re - a.im * b.im
}

/// `c0 + c1 z` for real `c0`, `c1`.
#[inline(always)]
fn lin(c0: f64, c1: f64, z: Cx) -> Cx {
    Cx::new(c0 + c1 * z.re, c1 * z.im)
}

/// `exp(z)` for `|z| <= 0.25`: Taylor of degree 11 (relative error below 1e-17),
/// by Estrin's scheme (the pairs `c_k + c_{k+1} z` combined by `z^2` and
/// `z^4`): seven complex products, at most four in a chain, where Horner's rule
/// takes eleven, all in a chain.
#[inline(always)]
fn cexp_small(z: Cx) -> Cx {
    let z2 = z.mul(z);
    let z4 = z2.mul(z2);
    let q0 = lin(1.0, 1.0, z).add(lin(0.5, 1.0 / 6.0, z).mul(z2));
    let q1 = lin(1.0 / 24.0, 1.0 / 120.0, z).add(lin(1.0 / 720.0, 1.0 / 5040.0, z).mul(z2));
    let q2 = lin(1.0 / 40320.0, 1.0 / 362_880.0, z).add(lin(1.0 / 3_628_800.0, 1.0 / 39_916_800.0, z).mul(z2));
    q0.add(q1.add(q2.mul(z4)).mul(z4))
}

/// `exp(z)` for `|z| <= 1`: [`cexp_small`] of `z / 4` squared twice.
#[inline(always)]
pub(crate) fn cexp_unit(z: Cx) -> Cx {
    let e = cexp_small(z.scale(0.25));
    let e = e.mul(e);
    e.mul(e)
}

/// `exp(z)` for `|z| <= 1e-3`: Taylor of degree 6 (relative error below 2e-21),
/// by Estrin's scheme as [`cexp_small`].
#[inline(always)]
pub(crate) fn cexp_tiny(z: Cx) -> Cx {
    let z2 = z.mul(z);
    let q0 = lin(1.0, 1.0, z).add(lin(0.5, 1.0 / 6.0, z).mul(z2));
    let q1 = lin(1.0 / 24.0, 1.0 / 120.0, z).add(z2.scale(1.0 / 720.0));
    q0.add(q1.mul(z2.mul(z2)))
}

/// `exp(z) = e^{Re z} (cos Im z + i sin Im z)` for a grid step of the closed
/// form (`|p dt| <= 1 / 2`): where `|Re z| < 0.1` and `|Im z| <= 0.5`, the real
/// factor by its [5/5] Padé approximant ([`crate::plant::decay`], error below
/// 1e-22) and the cosine and sine by their Taylor polynomials to `y^7` and
/// `y^6` in `y = (Im z)^2` (the first terms left out below 2.3e-17); about
/// half the operations of [`cexp_unit`]'s complex polynomial and squarings.
/// Elsewhere [`cexp`].
#[inline(always)]
pub(crate) fn cexp_step(z: Cx) -> Cx {
    if !(z.re.abs() < 0.1 && z.im.abs() <= 0.5) {
        return cexp(z);
    }
    let th = z.im;
    let y = th * th;
    let c = 1.0
        + y * (-1.0 / 2.0
            + y * (1.0 / 24.0
                + y * (-1.0 / 720.0
                    + y * (1.0 / 40_320.0
                        + y * (-1.0 / 3_628_800.0 + y * (1.0 / 479_001_600.0 + y * (-1.0 / 87_178_291_200.0)))))));
    let sn = th
        * (1.0
            + y * (-1.0 / 6.0
                + y * (1.0 / 120.0
                    + y * (-1.0 / 5040.0
                        + y * (1.0 / 362_880.0 + y * (-1.0 / 39_916_800.0 + y * (1.0 / 6_227_020_800.0)))))));
    let m = crate::plant::decay(-z.re);
    Cx::new(m * c, m * sn)
}

/// `exp(z)` for any `z` with `Re z <= 0` or moderate: [`cexp_unit`] of
/// `z / 2^k` squared `k` times, `2^k >= |z|` (each squaring at most doubles
/// the relative error); `libm` for a large argument.
#[inline]
pub(crate) fn cexp(z: Cx) -> Cx {
    let r = libm::sqrt(z.norm_sqr());
    if r <= 1.0 {
        return cexp_unit(z);
    }
    if r > 64.0 || !r.is_finite() {
        let m = libm::exp(z.re);
        return Cx::new(m * libm::cos(z.im), m * libm::sin(z.im));
    }
    let mut k = 0;
    let mut scale = 1.0;
    while scale < r {
        scale *= 2.0;
        k += 1;
    }
    let mut e = cexp_unit(z.scale(1.0 / scale));
    for _ in 0..k {
        e = e.mul(e);
    }
    e
}

/// The closed form of one step: position, velocity and the drive
/// `r = C v' + T x'` as functions of the local time `t`, from `ea = e^{-lam t}`
/// and `e = e^{pt}`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Closed {
    lam: f64,
    /// The oscillator's root `p = sigma + i omega`.
    pub p: Cx,
    c0: f64,
    ca: f64,
    caa: f64,
    cs: f64,
    z: Cx,
    kpa: Cx,
    k2p: Cx,
    kres: Cx,
    zp: Cx,
    kpa_d: Cx,
    k2p_d: Cx,
    // The drive: r = ra ea + raa ea^2 + rs |e|^2 + Re(rz e) + ea Re(rpa e)
    // + Re(r2p e^2) + t Re(rt e), and its slope's coefficients (`da`, `daa`,
    // `ds` those of the real modes: `-lam ra`, `-2 lam raa`, `2 sigma rs`).
    ra: f64,
    raa: f64,
    rs: f64,
    da: f64,
    daa: f64,
    ds: f64,
    rz: Cx,
    rpa: Cx,
    r2p: Cx,
    rt: Cx,
    dz: Cx,
    dpa: Cx,
    d2p: Cx,
    dt: Cx,
}

/// The plant's constants the closed form needs, with the parts of its
/// arithmetic that do not depend on the hysteresis branch (which changes only
/// `k_e`), computed once with the rig ([`Oscillator::new`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Oscillator {
    pub damping: f64,
    pub stiffness: f64,
    pub tr: f64,
    pub cap: f64,
    pub lam: f64,
    /// `sigma = Re p = -c / (2 m)`, the decay rate of the oscillator's modes, in 1/s.
    sigma: f64,
    /// `sigma^2`, in 1/s^2.
    sigma2: f64,
    /// `1 / m`, in 1/kg.
    inv_m: f64,
    /// `1 / (2 m)`, in 1/kg (`P'(p) = 2 m p + c = i 2 m omega`).
    inv_two_m: f64,
    /// `m lam^2` and `2 m lam`, in N/m and N s/m (`P(p - lam) = m lam^2 - i 2 m lam omega`).
    m_lam2: f64,
    two_m_lam: f64,
    /// `P(s) - k_e = m s^2 + c s` at `s = -lam`, `-2 lam` and `2 sigma`, in N/m.
    pol_lam: f64,
    pol_2lam: f64,
    pol_2sigma: f64,
}

impl Oscillator {
    /// The oscillator of mass `mass` (kg), damping `damping` (N s/m),
    /// stiffness `stiffness` (N/m), transformer ratio `tr` (N/V),
    /// capacitance `cap` (F), driven by the amplifier of rate `lam` (1/s).
    pub fn new(mass: f64, damping: f64, stiffness: f64, tr: f64, cap: f64, lam: f64) -> Self {
        let (m, c) = (mass, damping);
        let sigma = -0.5 * c / m;
        let pol = |x: f64| m * x * x + c * x;
        Self {
            damping,
            stiffness,
            tr,
            cap,
            lam,
            sigma,
            sigma2: sigma * sigma,
            inv_m: 1.0 / m,
            inv_two_m: 0.5 / m,
            m_lam2: m * lam * lam,
            two_m_lam: 2.0 * m * lam,
            pol_lam: pol(-lam),
            pol_2lam: pol(-2.0 * lam),
            pol_2sigma: pol(2.0 * sigma),
        }
    }
}

impl Closed {
    /// The closed form from `(x, x', v)` under command `u`, external force
    /// `force` (held), on the branch to second order `(w0, v_h0, 1 / D0, c2)`.
    /// None where the oscillator is not clearly underdamped (`omega` below a
    /// tenth of its undamped value) or a coefficient is not finite.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        o: &Oscillator,
        x: f64,
        xd: f64,
        v: f64,
        u: f64,
        force: f64,
        branch: (f64, f64, f64, f64),
    ) -> Option<Self> {
        let Oscillator { damping: c, stiffness: k, tr, cap, lam, sigma, .. } = *o;
        let (w0, vh0, inv_d, c2) = branch;
        let kappa = tr * inv_d;
        let ke = k + tr * kappa;
        // (By the reciprocal of `m`: the square root and `1 / omega`, on
        // which most of the coefficients wait, start one division earlier.)
        let ke_m = ke * o.inv_m;
        let om2 = ke_m - o.sigma2;
        if om2.is_nan() || om2 <= 0.01 * ke_m {
            return None;
        }
        let om = libm::sqrt(om2);
        let inv_om = 1.0 / om;
        let pp = Cx::new(sigma, om);
        let dv = v - u;
        let g = tr - kappa * cap;
        let a0 = g * u - tr * vh0 + kappa * w0 - force;
        let a1 = g * dv;
        let inv_ke = 1.0 / ke;
        let inv_pl = 1.0 / (o.pol_lam + ke);
        let x0 = a0 * inv_ke;
        let x1 = a1 * inv_pl;
        let al = x - x0 - x1;
        let be = (xd + lam * x1 - sigma * al) * inv_om;
        let mut z = Cx::new(al, -be);
        // The quadratic term's modes.
        let u0 = (cap * u + tr * x0 - w0) * inv_d;
        let ua = (cap * dv + tr * x1) * inv_d;
        let zu = z.scale(tr * inv_d);
        let q = -tr * c2;
        let qc = q * u0 * u0 * inv_ke;
        let qa = q * 2.0 * u0 * ua * inv_pl;
        let qaa = q * ua * ua / (o.pol_2lam + ke);
        let qs = q * 0.5 * zu.norm_sqr() / (o.pol_2sigma + ke);
        // `P` at `p - lam` and `2p` from `P(p) = 0` and `P'(p) = 2 m p + c =
        // i 2 m omega`: `P(p - lam) = m lam^2 - lam P'(p)`, `P(2p) = -2 c p - 3 k_e`.
        let pl = Cx::new(sigma - lam, om);
        let kpa = div(zu.scale(q * 2.0 * ua), Cx::new(o.m_lam2, -o.two_m_lam * om));
        let p2 = pp.scale(2.0);
        let k2p = div(zu.mul(zu).scale(q * 0.5), Cx::new(-2.0 * c * sigma - 3.0 * ke, -2.0 * c * om));
        // `K / P'(p) = -i K / (2 m omega)`.
        let kr = zu.scale(q * 2.0 * u0 * o.inv_two_m * inv_om);
        let kres = Cx::new(kr.im, -kr.re);
        let xq0 = qc + qa + qaa + qs + kpa.re + k2p.re;
        let xqd0 = -lam * qa - 2.0 * lam * qaa + 2.0 * sigma * qs + kpa.mul(pl).re + k2p.mul(p2).re + kres.re;
        let ah = -xq0;
        let bh = (-xqd0 - sigma * ah) * inv_om;
        z = z.add(Cx::new(ah, -bh));
        let (ca, caa, cs) = (x1 + qa, qaa, qs);
        let zp = z.mul(pp);
        let kpa_d = kpa.mul(pl);
        let k2p_d = k2p.mul(p2);
        let ra = -cap * lam * dv - tr * lam * ca;
        let raa = -2.0 * tr * lam * caa;
        let rs = 2.0 * tr * sigma * cs;
        let rz = zp.add(kres).scale(tr);
        let rpa = kpa_d.scale(tr);
        let r2p = k2p_d.scale(tr);
        let rt = kres.mul(pp).scale(tr);
        let closed = Closed {
            lam,
            p: pp,
            c0: x0 + qc,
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
            da: -lam * ra,
            daa: -2.0 * lam * raa,
            ds: 2.0 * sigma * rs,
            rz,
            rpa,
            r2p,
            rt,
            dz: rz.mul(pp).add(rt),
            dpa: rpa.mul(pl),
            d2p: r2p.mul(p2),
            dt: rt.mul(pp),
        };
        // A NaN or an infinity in any coefficient makes the sum one: one test.
        let sum = (closed.c0 + closed.ca + closed.caa + closed.cs)
            + (z.re + z.im + kpa.re + kpa.im)
            + (k2p.re + k2p.im + kres.re + kres.im);
        sum.is_finite().then_some(closed)
    }

    /// `(x, x')` at `t`.
    #[inline(always)]
    pub fn at(&self, t: f64, ea: f64, e: Cx) -> (f64, f64) {
        let e2 = e.mul(e);
        let es = e.norm_sqr();
        let eea = e.scale(ea);
        let eaa = ea * ea;
        let x = (self.c0 + self.ca * ea)
            + (self.caa * eaa + self.cs * es)
            + (re_mul(self.z, e) + re_mul(self.kpa, eea))
            + (re_mul(self.k2p, e2) + t * re_mul(self.kres, e));
        let xd = (-self.lam * self.ca * ea - 2.0 * self.lam * self.caa * eaa)
            + (2.0 * self.p.re * self.cs * es + re_mul(self.zp, e))
            + (re_mul(self.kpa_d, eea) + re_mul(self.k2p_d, e2))
            + re_mul(self.kres, e.add(self.p.mul(e).scale(t)));
        (x, xd)
    }

    /// A bound on the drive's curvature `|r''|` over `[0, h]`: each mode's
    /// coefficient times the square of its rate (`|e^{pt}| <= 1` and
    /// `e^{-lam t} <= 1` for `t >= 0`; the mode `t e^{pt}` has the second
    /// derivative `(2 p + p^2 t) e^{pt}`), infinite where the oscillator is
    /// not damped (`Re p > 0`).
    #[inline(always)]
    pub fn drive_curvature_bound(&self, h: f64) -> f64 {
        let (lam, p) = (self.lam, self.p);
        if !(p.re <= 0.0) {
            return f64::INFINITY;
        }
        let p2 = p.norm_sqr();
        let pl2 = (p.re - lam) * (p.re - lam) + p.im * p.im;
        let abs = |z: Cx| libm::sqrt(z.norm_sqr());
        (self.ra.abs() * (lam * lam) + self.raa.abs() * (4.0 * lam * lam))
            + (self.rs.abs() * (4.0 * p.re * p.re) + abs(self.rz) * p2)
            + (abs(self.rpa) * pl2 + abs(self.r2p) * (4.0 * p2))
            + abs(self.rt) * (2.0 * libm::sqrt(p2) + p2 * h)
    }

    /// The drive and its slope at the step's start: [`Closed::drive_and_slope`]
    /// at `t = 0` (`e^{-lam t} = 1`, `e^{pt} = 1`) by its sums alone, the same
    /// terms in the same order (so the same values for finite coefficients).
    #[inline(always)]
    pub fn drive_and_slope_at_start(&self) -> (f64, f64) {
        let r = (self.ra + self.raa) + (self.rs + self.rz.re) + (self.rpa.re + self.r2p.re);
        let d = (self.da + self.daa) + (self.ds + self.dz.re) + (self.dpa.re + self.d2p.re);
        (r, d)
    }

    /// The drive and its slope at `t`.
    #[inline(always)]
    pub fn drive_and_slope(&self, t: f64, ea: f64, e: Cx) -> (f64, f64) {
        let e2 = e.mul(e);
        let (eaa, es) = (ea * ea, e.norm_sqr());
        let r = (self.ra * ea + self.raa * eaa)
            + (self.rs * es + re_mul(self.rz, e))
            + (ea * re_mul(self.rpa, e) + re_mul(self.r2p, e2))
            + t * re_mul(self.rt, e);
        let d = (self.da * ea + self.daa * eaa)
            + (self.ds * es + re_mul(self.dz, e))
            + (ea * re_mul(self.dpa, e) + re_mul(self.d2p, e2))
            + t * re_mul(self.dt, e);
        (r, d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cexp_matches_libm() {
        for &(re, im) in &[(0.0, 0.0), (-0.1, 0.9), (-1.5, 6.3), (-0.3, -20.0), (0.2, 3.0), (-80.0, 100.0)] {
            let e = cexp(Cx::new(re, im));
            let m = libm::exp(re);
            let (c, s) = (m * libm::cos(im), m * libm::sin(im));
            let scale = m.max(1e-300);
            assert!((e.re - c).abs() <= 1e-13 * scale && (e.im - s).abs() <= 1e-13 * scale, "{re} {im}: {e:?}");
        }
        for &(re, im) in
            &[(0.0, 0.0), (-0.003, 0.5), (-0.0999, -0.5), (0.05, 0.31), (-0.01, 1e-9), (-0.2, 0.4), (-0.01, 0.7)]
        {
            let e = cexp_step(Cx::new(re, im));
            let m = libm::exp(re);
            let (c, s) = (m * libm::cos(im), m * libm::sin(im));
            assert!((e.re - c).abs() <= 4e-16 * m && (e.im - s).abs() <= 4e-16 * m, "step {re} {im}: {e:?}");
        }
        let t = cexp_tiny(Cx::new(-3e-4, 7e-4));
        let m = libm::exp(-3e-4);
        assert!((t.re - m * libm::cos(7e-4)).abs() < 4e-16 && (t.im - m * libm::sin(7e-4)).abs() < 4e-16);
    }

    /// Without hysteresis curvature (`c2 = 0`) the closed form solves the
    /// linear oscillator: its residual `m x'' + c x' + k_e x - A(t)` vanishes
    /// (by differences), and it starts at the given state.
    #[test]
    fn closed_form_starts_at_the_state_and_solves_the_oscillator() {
        let o = Oscillator::new(0.05, 60.0, 2.0e7, 6.0, 2.0e-6, 1.0 / 20e-6);
        let (w0, vh0, inv_d, c2) = (1.0e-4, 3.0, 1.0 / 4.0e-6, 0.0);
        let (x, xd, v, u, f) = (1.0e-6, 2.0e-3, 40.0, 55.0, 3.0);
        let cl = Closed::new(&o, x, xd, v, u, f, (w0, vh0, inv_d, c2)).expect("underdamped");
        let (x0, xd0) = cl.at(0.0, 1.0, Cx::new(1.0, 0.0));
        assert!((x0 - x).abs() < 1e-18 && (xd0 - xd).abs() < 1e-12, "{x0} {xd0}");
        let pos = |t: f64| cl.at(t, libm::exp(-o.lam * t), cexp(cl.p.scale(t)));
        let kappa = o.tr * inv_d;
        let ke = o.stiffness + o.tr * kappa;
        for &t in &[3e-6, 2e-5, 7e-5] {
            let hd = 1e-8;
            let (xm, _) = pos(t - hd);
            let (x1, v1) = pos(t);
            let (xp, _) = pos(t + hd);
            let acc = (xp - 2.0 * x1 + xm) / (hd * hd);
            let vt = u + (v - u) * libm::exp(-o.lam * t);
            let rhs = (o.tr - kappa * o.cap) * vt - o.tr * vh0 + kappa * w0 - f;
            let res = acc / o.inv_m + o.damping * v1 + ke * x1 - rhs;
            assert!(res.abs() < 1e-4 * rhs.abs().max(ke * x1.abs()), "t {t}: residual {res}");
        }
    }
}
