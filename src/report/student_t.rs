//! Student's t distribution at real degrees of freedom: what a Welch interval needs, since the
//! Welch–Satterthwaite degrees of freedom are rarely whole (three seeds a side give 2 to 4).
//! Rounding them down to a table's row widens the interval; at df = 2.2 the table's 4.303 against
//! the exact 3.949.

/// `ln Γ(x)` for `x > 0` (Lanczos, g = 7, nine coefficients: about 15 significant digits).
fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Γ(x) Γ(1 - x) = π / sin(π x).
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let t = x + G + 0.5;
    let series = C[1..].iter().enumerate().fold(C[0], |sum, (i, c)| sum + c / (x + i as f64 + 1.0));
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + series.ln()
}

/// The regularised incomplete beta function `I_x(a, b)`, by its continued fraction (modified
/// Lentz), on the side of `x` where the fraction converges fast.
fn incomplete_beta(x: f64, a: f64, b: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    if x > (a + 1.0) / (a + b + 2.0) {
        return 1.0 - incomplete_beta(1.0 - x, b, a);
    }
    let front = (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp() / a;
    const TINY: f64 = 1e-300;
    let (mut c, mut d) = (1.0, 1.0 - (a + b) * x / (a + 1.0));
    d = 1.0 / if d.abs() < TINY { TINY } else { d };
    let mut fraction = d;
    for m in 1..=300 {
        let m = m as f64;
        // The even term, then the odd one, of the fraction's numerators.
        for numerator in [
            m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0)),
        ] {
            d = 1.0 + numerator * d;
            d = 1.0 / if d.abs() < TINY { TINY } else { d };
            c = 1.0 + numerator / c;
            c = if c.abs() < TINY { TINY } else { c };
            fraction *= c * d;
        }
        if (c * d - 1.0).abs() < 1e-15 {
            break;
        }
    }
    front * fraction
}

/// `P(T <= t)` for `T` Student-t with `df > 0` degrees of freedom.
pub fn cdf(t: f64, df: f64) -> f64 {
    let tail = 0.5 * incomplete_beta(df / (df + t * t), df / 2.0, 0.5);
    if t >= 0.0 {
        1.0 - tail
    } else {
        tail
    }
}

/// The two-sided 95% quantile, `t` with `P(T <= t) = 0.975`, at real `df`; 0 for `df <= 0`
/// (one value: no spread to scale).
pub fn quantile_95(df: f64) -> f64 {
    if df <= 0.0 || df.is_nan() {
        return 0.0;
    }
    // The quantile falls as df grows, from 12.71 at df = 1; below df = 1 it grows without bound.
    let (mut low, mut high) = (0.0, 16.0);
    while cdf(high, df) < 0.975 {
        high *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (low + high);
        if cdf(mid, df) < 0.975 {
            low = mid;
        } else {
            high = mid;
        }
        if high - low < 1e-12 {
            break;
        }
    }
    0.5 * (low + high)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ln_gamma_matches_factorials_and_the_half() {
        for (n, factorial) in [(1.0, 1.0), (2.0, 1.0), (5.0, 24.0), (11.0, 3_628_800.0)] {
            assert!((ln_gamma(n) - f64::ln(factorial)).abs() < 1e-12, "{n}");
        }
        // Γ(1/2) = sqrt(π); Γ(1/4) = 3.625609908221908.
        assert!((ln_gamma(0.5) - std::f64::consts::PI.sqrt().ln()).abs() < 1e-13);
        assert!((ln_gamma(0.25) - 3.625_609_908_221_908_f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn the_cdf_has_its_closed_forms_at_one_and_two_degrees_of_freedom() {
        for t in [-3.0, -0.7, 0.0, 0.4, 1.0, 2.5, 40.0] {
            // df = 1 is the Cauchy distribution; df = 2 has F(t) = 1/2 + t / (2 sqrt(2 + t^2)).
            let cauchy = 0.5 + f64::atan(t) / std::f64::consts::PI;
            let two = 0.5 + t / (2.0 * (2.0 + t * t).sqrt());
            assert!((cdf(t, 1.0) - cauchy).abs() < 1e-12, "df 1, t {t}: {}", cdf(t, 1.0));
            assert!((cdf(t, 2.0) - two).abs() < 1e-12, "df 2, t {t}: {}", cdf(t, 2.0));
        }
    }

    #[test]
    fn quantiles_match_the_printed_tables_and_scipy_between_their_rows() {
        // Whole df: the usual table to its 3 decimals.
        for (df, t) in [(1.0, 12.706), (2.0, 4.303), (3.0, 3.182), (4.0, 2.776), (10.0, 2.228), (30.0, 2.042)] {
            assert!((quantile_95(df) - t).abs() < 5e-4, "df {df}: {}", quantile_95(df));
        }
        // Fractional df, against scipy.stats.t.ppf(0.975, df) (scipy 1.17.1).
        for (df, t) in
            [(2.2, 3.948_720_749_712_723), (3.38, 2.989_307_389_932_951_4), (4.0755, 2.756_277_497_259_266_5)]
        {
            assert!((quantile_95(df) - t).abs() < 1e-9, "df {df}: {} against {t}", quantile_95(df));
        }
        // Large df approach the normal's 1.959964; none or one value: no interval.
        assert!((quantile_95(1e7) - 1.959_964).abs() < 1e-5);
        assert_eq!((quantile_95(0.0), quantile_95(f64::NAN)), (0.0, 0.0));
    }
}
