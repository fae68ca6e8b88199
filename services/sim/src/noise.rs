//! Portable seeded value noise: integer hashing and polynomial interpolation only (no
//! transcendental functions), so the same seed gives bit-identical worlds on every machine.

/// A 64-bit integer hash of a lattice point and a seed (splitmix64 finaliser).
pub fn hash2(ix: i64, iy: i64, seed: u64) -> u64 {
    let mut z = seed
        ^ (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The hash mapped to [0, 1).
pub fn hash01(ix: i64, iy: i64, seed: u64) -> f64 {
    (hash2(ix, iy, seed) >> 11) as f64 / (1u64 << 53) as f64
}

fn quintic(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Smooth value noise in [-1, 1] with a unit lattice.
pub fn value(x: f64, y: f64, seed: u64) -> f64 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i64, fy as i64);
    let (tx, ty) = (quintic(x - fx), quintic(y - fy));
    let a = hash01(ix, iy, seed);
    let b = hash01(ix + 1, iy, seed);
    let c = hash01(ix, iy + 1, seed);
    let d = hash01(ix + 1, iy + 1, seed);
    let v = a + (b - a) * tx + (c - a) * ty + (a - b - c + d) * tx * ty;
    v * 2.0 - 1.0
}

/// Fractal sum of `octaves` octaves of [`value`] noise, normalised to about [-1, 1].
pub fn fbm(x: f64, y: f64, octaves: u32, seed: u64) -> f64 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        sum += amp
            * value(
                x * f + 17.3 * o as f64,
                y * f - 9.1 * o as f64,
                seed.wrapping_add(o as u64),
            );
        norm += amp;
        amp *= 0.5;
        f *= 2.03;
    }
    sum / norm
}

/// Ridged fractal noise in about [0, 1]: sharp crests, for mountain ranges.
pub fn ridged(x: f64, y: f64, octaves: u32, seed: u64) -> f64 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        let n = 1.0
            - value(
                x * f + 5.7 * o as f64,
                y * f + 3.3 * o as f64,
                seed ^ (0xA5A5 + o as u64),
            )
            .abs();
        sum += amp * n * n;
        norm += amp;
        amp *= 0.5;
        f *= 2.1;
    }
    sum / norm
}

/// Hermite smoothstep from `e0` to `e1` (either order).
pub fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_seeded() {
        let mut differ = false;
        for i in 0..500 {
            let (x, y) = (i as f64 * 0.37 - 50.0, i as f64 * 0.11 + 3.0);
            let v = value(x, y, 1);
            assert!((-1.0..=1.0).contains(&v));
            let f = fbm(x, y, 5, 1);
            assert!((-1.0..=1.0).contains(&f));
            let r = ridged(x, y, 4, 1);
            assert!((0.0..=1.0).contains(&r));
            differ |= value(x, y, 2) != v;
            assert_eq!(value(x, y, 1), v);
        }
        assert!(differ);
    }
}
