//! Range checks shared by the stages' `validate()`: every count, size, offset and time
//! limit of a stage has a stated range, so a configuration that would run for hours or
//! divide by zero is refused before any work. Each check names the key and the range.

/// `value` must be finite and within `lo..=hi`.
pub(crate) fn in_range(name: &str, value: f64, lo: f64, hi: f64) -> Result<(), String> {
    if value.is_finite() && (lo..=hi).contains(&value) {
        Ok(())
    } else {
        Err(format!("{name} = {value} (use {lo}–{hi})"))
    }
}

/// `value` must be finite, above `lo` and at most `hi`.
pub(crate) fn above(name: &str, value: f64, lo: f64, hi: f64) -> Result<(), String> {
    if value.is_finite() && value > lo && value <= hi {
        Ok(())
    } else {
        Err(format!("{name} = {value} (use a number above {lo}, at most {hi})"))
    }
}

/// A count of at most `hi`.
pub(crate) fn at_most(name: &str, value: usize, hi: usize) -> Result<(), String> {
    if value <= hi {
        Ok(())
    } else {
        Err(format!("{name} = {value} (use at most {hi})"))
    }
}

/// The longest time limit any stage takes: one day.
pub(crate) const MAX_SECONDS: f64 = 86_400.0;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_refuse_nan_infinity_and_out_of_range_naming_the_key() {
        assert!(in_range("k", 1.0, 0.0, 2.0).is_ok());
        for v in [f64::NAN, f64::INFINITY, -1.0, 3.0] {
            let e = in_range("offset_voxels", v, 0.0, 2.0).unwrap_err();
            assert!(e.contains("offset_voxels") && e.contains("0–2"), "{e}");
        }
        assert!(above("t", 0.0, 0.0, 1.0).is_err() && above("t", 1.0, 0.0, 1.0).is_ok());
        assert!(at_most("iterations", 1_000_000_000, 10_000).unwrap_err().contains("at most 10000"));
    }
}
