//! Nelder–Mead on batches of points, for the direct search of the privileged law.

type BatchFn<'f> = dyn Fn(&[Vec<f64>]) -> Result<Vec<f64>, String> + 'f;

/// Minimises `f` (evaluated on batches, so the simplex and each reflection run in
/// parallel) within about `budget` evaluations.
pub(super) fn nelder_mead(
    f: impl Fn(&[Vec<f64>]) -> Result<Vec<f64>, String>,
    x0: &[f64],
    steps: &[f64],
    budget: usize,
) -> Result<(Vec<f64>, f64), String> {
    let f: &BatchFn = &f;
    let n = x0.len();
    let mut simplex: Vec<Vec<f64>> = vec![x0.to_vec()];
    for i in 0..n {
        let mut x = x0.to_vec();
        x[i] += steps[i];
        simplex.push(x);
    }
    let mut values = f(&simplex)?;
    let mut used = simplex.len();
    while used < budget {
        let mut order: Vec<usize> = (0..=n).collect();
        order.sort_by(|a, b| values[*a].total_cmp(&values[*b]));
        simplex = order.iter().map(|i| simplex[*i].clone()).collect();
        values = order.iter().map(|i| values[*i]).collect();
        let centroid: Vec<f64> = (0..n).map(|j| simplex[..n].iter().map(|x| x[j]).sum::<f64>() / n as f64).collect();
        let along = |t: f64| -> Vec<f64> { (0..n).map(|j| centroid[j] + t * (simplex[n][j] - centroid[j])).collect() };
        // Reflection and expansion together (one batch), then contraction if needed.
        let trial = f(&[along(-1.0), along(-2.0)])?;
        used += 2;
        if trial[1] < trial[0] && trial[1] < values[0] {
            (simplex[n], values[n]) = (along(-2.0), trial[1]);
        } else if trial[0] < values[n - 1] {
            (simplex[n], values[n]) = (along(-1.0), trial[0]);
        } else {
            let c = f(&[along(0.5)])?;
            used += 1;
            if c[0] < values[n] {
                (simplex[n], values[n]) = (along(0.5), c[0]);
            } else {
                for i in 1..=n {
                    simplex[i] = (0..n).map(|j| simplex[0][j] + 0.5 * (simplex[i][j] - simplex[0][j])).collect();
                }
                let shrunk = f(&simplex[1..])?;
                used += n;
                values[1..].copy_from_slice(&shrunk);
            }
        }
    }
    let i = (0..=n).min_by(|a, b| values[*a].total_cmp(&values[*b])).unwrap_or(0);
    Ok((simplex[i].clone(), values[i]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nelder_mead_finds_a_quadratic_minimum() {
        let f = |xs: &[Vec<f64>]| Ok(xs.iter().map(|x| (x[0] - 1.5).powi(2) + 3.0 * (x[1] + 0.5).powi(2)).collect());
        let (x, fx) = nelder_mead(f, &[0.0, 0.0], &[0.5, 0.5], 200).unwrap();
        assert!((x[0] - 1.5).abs() < 1e-3 && (x[1] + 0.5).abs() < 1e-3 && fx < 1e-5, "{x:?} {fx}");
    }
}
