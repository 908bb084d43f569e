//! NumPy's float64 reductions, in NumPy's order of operations, so that rewards computed here round
//! exactly as Gymnasium's do (a different summation order differs in the last bit).

/// `np.sum` of a float64 array: the reduction starts from 0 and adds NumPy's pairwise sum
/// (8 accumulators up to 128 entries, halves beyond).
pub(crate) fn sum(values: &[f64]) -> f64 {
    0.0 + pairwise(values)
}

fn pairwise(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        a.iter().fold(0.0, |acc, x| acc + x)
    } else if n <= 128 {
        let mut r = [0.0; 8];
        r.copy_from_slice(&a[..8]);
        let full = n - n % 8;
        let mut i = 8;
        while i < full {
            for j in 0..8 {
                r[j] += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for x in &a[full..] {
            res += x;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise(&a[..n2]) + pairwise(&a[n2..])
    }
}

/// `np.linalg.norm` of a small float64 vector: `sqrt(dot(x, x))`, where the BLAS dot accumulates
/// with fused multiply-adds.
pub(crate) fn norm(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |acc, x| x.mul_add(*x, acc)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairwise_sum_is_a_sum() {
        for n in [0usize, 1, 7, 8, 17, 84, 129, 300] {
            let v: Vec<f64> = (0..n).map(|i| i as f64).collect();
            assert_eq!(sum(&v), (n * n.saturating_sub(1) / 2) as f64, "n = {n}");
        }
    }

    #[test]
    fn norm_of_a_3_4_5_triangle() {
        assert_eq!(norm(&[3.0, 4.0]), 5.0);
        assert_eq!(norm(&[0.0, 0.0, 0.0]), 0.0);
    }
}
