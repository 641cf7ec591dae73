//! Timestamps as integer nanoseconds, like EuRoC.

use std::fmt;
use std::ops::{Add, Sub};

/// A point in time in integer nanoseconds (EuRoC/ASL convention).
///
/// The epoch is whatever the data source uses (UNIX time for EuRoC, `0` for simulations).
///
/// ```
/// use sensor_types::Timestamp;
/// let t = Timestamp::from_secs_f64(1.5);
/// assert_eq!(t.as_nanos(), 1_500_000_000);
/// assert_eq!((t + Timestamp::from_nanos(5)).as_nanos(), 1_500_000_005);
/// ```
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Timestamp(i64);

impl Timestamp {
    /// The time zero.
    pub const ZERO: Self = Self(0);

    /// A timestamp from nanoseconds.
    #[must_use]
    pub const fn from_nanos(ns: i64) -> Self {
        Self(ns)
    }

    /// The timestamp in nanoseconds.
    #[must_use]
    pub const fn as_nanos(self) -> i64 {
        self.0
    }

    /// A timestamp from seconds, rounded to the nearest nanosecond (saturating).
    #[must_use]
    pub fn from_secs_f64(secs: f64) -> Self {
        // `as` saturates on overflow and maps NaN to 0.
        Self((secs * 1e9).round() as i64)
    }

    /// The timestamp in seconds (loses precision below ~0.2 us for UNIX-epoch times).
    #[must_use]
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }

    /// `self - earlier` in seconds.
    #[must_use]
    pub fn secs_since(self, earlier: Self) -> f64 {
        // In i128: two timestamps read from files may be any i64s.
        (i128::from(self.0) - i128::from(earlier.0)) as f64 * 1e-9
    }

    /// The timestamp formatted as exact decimal seconds with 9 fractional digits
    /// (the TUM file convention), e.g. `1403715273.262142976`.
    #[must_use]
    pub fn to_decimal_secs(self) -> String {
        let sign = if self.0 < 0 { "-" } else { "" };
        let abs = self.0.unsigned_abs();
        format!("{sign}{}.{:09}", abs / 1_000_000_000, abs % 1_000_000_000)
    }

    /// Parses exact decimal seconds such as `1403715273.262142976`, `12`, `-0.5` or
    /// `1.403715273262142976e9`, keeping nanoseconds (finer digits are truncated). Returns
    /// `None` on garbage or overflow.
    #[must_use]
    pub fn parse_decimal_secs(s: &str) -> Option<Self> {
        parse_scaled(s, 9, false).map(Self)
    }

    /// Parses an integer count of nanoseconds, also written in scientific notation
    /// (`1403636589763555584`, `1.403636589763555584e18`), exactly: the digits are read as
    /// an integer, not through `f64`. `None` on garbage, overflow, or a fraction of a
    /// nanosecond (`1.5`).
    #[must_use]
    pub fn parse_decimal_nanos(s: &str) -> Option<Self> {
        parse_scaled(s, 0, true).map(Self)
    }
}

/// `s` (`[-+]digits[.digits][(e|E)[-+]digits]`) times `10^shift`, truncated toward zero to an
/// integer (or `None` if `exact` and a fraction is left), computed on the decimal digits.
fn parse_scaled(s: &str, shift: i32, exact: bool) -> Option<i64> {
    let s = s.trim();
    let (neg, body) = match s.as_bytes().first() {
        Some(b'-') => (true, &s[1..]),
        Some(b'+') => (false, &s[1..]),
        _ => (false, s),
    };
    let (mantissa, exponent) = match body.find(['e', 'E']) {
        Some(i) => {
            let e = &body[i + 1..];
            let digits = e.strip_prefix(['-', '+']).unwrap_or(e);
            if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) || digits.len() > 4
            {
                return None;
            }
            (&body[..i], e.parse::<i32>().ok()?)
        }
        None => (body, 0),
    };
    let (int_part, frac_part) = mantissa.split_once('.').unwrap_or((mantissa, ""));
    if int_part.is_empty() && frac_part.is_empty() {
        return None;
    }
    let all_digits = |p: &str| p.bytes().all(|b| b.is_ascii_digit());
    if !all_digits(int_part) || !all_digits(frac_part) {
        return None;
    }
    // Digit k of `int_part frac_part` (from the left) weighs 10^(scale + int_len - 1 - k).
    let scale = exponent.checked_add(shift)?;
    let mut value: i64 = 0;
    let mut position = scale.checked_add(i32::try_from(int_part.len()).ok()?)?;
    for b in int_part.bytes().chain(frac_part.bytes()) {
        position -= 1;
        let digit = i64::from(b - b'0');
        // Digits at or above 10^0 count; finer ones are truncated.
        if position >= 0 {
            if position > 18 {
                if digit != 0 {
                    return None;
                }
                continue;
            }
            value = value.checked_add(digit.checked_mul(10_i64.checked_pow(position as u32)?)?)?;
        } else if exact && digit != 0 {
            return None;
        }
    }
    Some(if neg { -value } else { value })
}

impl Add for Timestamp {
    type Output = Self;
    fn add(self, rhs: Self) -> Self {
        Self(self.0.saturating_add(rhs.0))
    }
}

impl Sub for Timestamp {
    type Output = Self;
    fn sub(self, rhs: Self) -> Self {
        Self(self.0.saturating_sub(rhs.0))
    }
}

impl fmt::Display for Timestamp {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn decimal_round_trip_examples() {
        let t = Timestamp::from_nanos(1_403_715_273_262_142_976);
        assert_eq!(t.to_decimal_secs(), "1403715273.262142976");
        assert_eq!(Timestamp::parse_decimal_secs(&t.to_decimal_secs()), Some(t));
        assert_eq!(
            Timestamp::parse_decimal_secs("1.5"),
            Some(Timestamp::from_nanos(1_500_000_000))
        );
        assert_eq!(
            Timestamp::parse_decimal_secs("-0.25"),
            Some(Timestamp::from_nanos(-250_000_000))
        );
        assert_eq!(Timestamp::parse_decimal_secs("abc"), None);
        assert_eq!(Timestamp::parse_decimal_secs("."), None);
        assert_eq!(
            Timestamp::parse_decimal_secs("1e5"),
            Some(Timestamp::from_nanos(100_000_000_000_000))
        );
        assert_eq!(
            Timestamp::parse_decimal_secs("1.403715273262142976E9"),
            Some(t)
        );
        assert_eq!(Timestamp::parse_decimal_secs("1e"), None);
        assert_eq!(Timestamp::parse_decimal_secs("1e99999"), None);
        // 1e10 s is 1e19 ns, beyond i64; 1e9 s is not.
        assert_eq!(Timestamp::parse_decimal_secs("1e+10"), None);
        assert_eq!(
            Timestamp::parse_decimal_secs("1e+9"),
            Some(Timestamp::from_nanos(1_000_000_000_000_000_000))
        );
        // Nanoseconds, exactly (f64 would round 1403636589763555584 to ...555520 or ...555648).
        let n = Timestamp::from_nanos(1_403_636_589_763_555_584);
        assert_eq!(
            Timestamp::parse_decimal_nanos("1403636589763555584"),
            Some(n)
        );
        assert_eq!(
            Timestamp::parse_decimal_nanos("1.403636589763555584e18"),
            Some(n)
        );
        assert_eq!(
            Timestamp::parse_decimal_nanos("14036365897635555.84e2"),
            Some(n)
        );
        assert_eq!(
            Timestamp::parse_decimal_nanos("1.4036365897635556e+18"),
            Some(Timestamp::from_nanos(1_403_636_589_763_555_600))
        );
        assert_eq!(
            Timestamp::parse_decimal_nanos("+12.0"),
            Some(Timestamp::from_nanos(12))
        );
        assert_eq!(Timestamp::parse_decimal_nanos("12.9"), None);
        assert_eq!(Timestamp::parse_decimal_nanos("9.3e18"), None);
        assert_eq!(Timestamp::parse_decimal_nanos("5e-3"), None);
    }

    proptest! {
        #[test]
        fn decimal_round_trip(ns in any::<i64>().prop_filter("no min", |v| *v != i64::MIN)) {
            let t = Timestamp::from_nanos(ns);
            prop_assert_eq!(Timestamp::parse_decimal_secs(&t.to_decimal_secs()), Some(t));
        }

        #[test]
        fn parse_never_panics(s in ".{0,40}") {
            let _ = Timestamp::parse_decimal_secs(&s);
            let _ = Timestamp::parse_decimal_nanos(&s);
        }

        #[test]
        fn scientific_nanoseconds_are_exact(ns in 0i64..i64::MAX, k in 0usize..19) {
            // `ns` written as d.ddd…e<k>-style: the digits with the point moved k places.
            let digits = ns.to_string();
            let k = k.min(digits.len() - 1);
            let (a, b) = digits.split_at(digits.len() - k);
            let text = if b.is_empty() { a.to_string() } else { format!("{a}.{b}e{k}") };
            prop_assert_eq!(Timestamp::parse_decimal_nanos(&text), Some(Timestamp::from_nanos(ns)));
        }
    }
}

#[cfg(test)]
mod overflow_tests {
    use super::*;

    #[test]
    fn differences_of_extreme_timestamps_do_not_overflow() {
        let (a, b) = (
            Timestamp::from_nanos(i64::MAX),
            Timestamp::from_nanos(i64::MIN),
        );
        assert!(a.secs_since(b) > 1.8e10);
        assert!(b.secs_since(a) < -1.8e10);
    }
}
