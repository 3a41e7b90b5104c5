//! A procedural multi-vehicle lidar simulator faithful to how CODD was made (semantics §9).

pub mod bvh;
pub mod cache;
pub mod gnss;
pub mod lidar;
pub mod mesh;
pub mod snippet;
pub mod town;

use town::TownStyle;

/// Which towns (maps) a split uses. Train, validation and test never share a map; every split mixes
/// styles (map `m` has style `m mod 8` and town seed `m`).
pub fn split_maps(split: &str) -> Option<Vec<u32>> {
    match split {
        "train" => Some((1..=16).collect()),
        "val" | "validation" => Some((17..=20).collect()),
        "test" => Some((21..=24).collect()),
        _ => None,
    }
}

/// Towns beyond a split's own (`fastreg simulate --towns`), e.g. more training towns: `25-40`,
/// `3,5,9`, or a mix (`1-4,30`). A town of another split is refused, so that validation and test
/// towns stay unseen in training (and the other way round). Returns the towns in the order given.
pub fn parse_towns(split: &str, spec: &str) -> Result<Vec<u32>, String> {
    let own = split_maps(split).ok_or_else(|| format!("unknown split `{split}`"))?;
    let mut towns = Vec::new();
    for part in spec.split(',').map(str::trim) {
        let num =
            |t: &str| t.trim().parse::<u32>().map_err(|_| format!("--towns `{spec}`: `{t}` is not a town number"));
        let (a, b) = match part.split_once('-') {
            Some((a, b)) => (num(a)?, num(b)?),
            None => (num(part)?, num(part)?),
        };
        if a > b {
            return Err(format!("--towns `{spec}`: the range `{part}` is empty"));
        }
        towns.extend(a..=b);
    }
    for other in ["train", "val", "test"].into_iter().filter(|o| split_maps(o) != Some(own.clone())) {
        let held = split_maps(other).unwrap_or_default();
        if let Some(t) = towns.iter().find(|t| held.contains(t)) {
            return Err(format!("--towns `{spec}`: town {t} belongs to the {other} split, not to {split}"));
        }
    }
    Ok(towns)
}

/// The style of map `m`.
pub fn map_style(m: u32) -> TownStyle {
    TownStyle::ALL[m as usize % TownStyle::ALL.len()]
}

/// Half size (m) of every generated town.
pub const TOWN_HALF: f64 = 300.0;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extra_towns_parse_and_stay_out_of_the_other_splits() {
        assert_eq!(parse_towns("train", "25-28"), Ok(vec![25, 26, 27, 28]));
        assert_eq!(parse_towns("train", "30, 1-2,40"), Ok(vec![30, 1, 2, 40]));
        assert_eq!(parse_towns("val", "18"), Ok(vec![18]));
        let e = parse_towns("train", "15-18").err().unwrap_or_default();
        assert!(e.contains("town 17") && e.contains("val"), "{e}");
        let e = parse_towns("test", "3").err().unwrap_or_default();
        assert!(e.contains("town 3") && e.contains("train"), "{e}");
        for bad in ["", "x", "5-", "9-3", "1-2-3"] {
            assert!(parse_towns("train", bad).is_err(), "{bad}");
        }
        assert!(parse_towns("all", "25").is_err());
    }
}
