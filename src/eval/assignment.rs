//! Minimum-cost perfect assignment on a dense n×n cost matrix: the shortest-augmenting-path
//! Hungarian algorithm with row/column potentials (the Jonker–Volgenant formulation), O(n³).

/// For a row-major n×n `cost`, the column assigned to each row in a minimum-cost assignment.
pub fn min_cost_assignment(cost: &[f64], n: usize) -> Vec<usize> {
    assert_eq!(cost.len(), n * n, "cost matrix must be n×n");
    // Potentials u (rows) and v (columns), 1-based with column 0 as the virtual start.
    let mut u = vec![0f64; n + 1];
    let mut v = vec![0f64; n + 1];
    let mut row_of_col = vec![0usize; n + 1]; // 0 = unassigned
    let mut way = vec![0usize; n + 1];
    let mut min_to = vec![0f64; n + 1];
    let mut used = vec![false; n + 1];
    for row in 1..=n {
        row_of_col[0] = row;
        let mut col0 = 0usize;
        min_to.iter_mut().for_each(|x| *x = f64::INFINITY);
        used.iter_mut().for_each(|x| *x = false);
        // Grow a shortest-path tree from `row` until it reaches a free column.
        loop {
            used[col0] = true;
            let r0 = row_of_col[col0];
            let mut delta = f64::INFINITY;
            let mut col1 = 0usize;
            for c in 1..=n {
                if !used[c] {
                    let reduced = cost[(r0 - 1) * n + (c - 1)] - u[r0] - v[c];
                    if reduced < min_to[c] {
                        min_to[c] = reduced;
                        way[c] = col0;
                    }
                    if min_to[c] < delta {
                        delta = min_to[c];
                        col1 = c;
                    }
                }
            }
            for c in 0..=n {
                if used[c] {
                    u[row_of_col[c]] += delta;
                    v[c] -= delta;
                } else {
                    min_to[c] -= delta;
                }
            }
            col0 = col1;
            if row_of_col[col0] == 0 {
                break;
            }
        }
        // Flip the augmenting path.
        loop {
            let prev = way[col0];
            row_of_col[col0] = row_of_col[prev];
            col0 = prev;
            if col0 == 0 {
                break;
            }
        }
    }
    let mut col_of_row = vec![0usize; n];
    for c in 1..=n {
        if row_of_col[c] > 0 {
            col_of_row[row_of_col[c] - 1] = c - 1;
        }
    }
    col_of_row
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn matches_brute_force_on_small_matrices() {
        let mut rng = crate::geometry::Rng::new(3);
        for n in 1..=6 {
            let cost: Vec<f64> = (0..n * n).map(|_| rng.f64()).collect();
            let a = min_cost_assignment(&cost, n);
            let got: f64 = a.iter().enumerate().map(|(i, &j)| cost[i * n + j]).sum();
            // brute force over permutations
            let mut perm: Vec<usize> = (0..n).collect();
            let mut best = f64::INFINITY;
            permute(&mut perm, 0, &mut |p| {
                best = best.min(p.iter().enumerate().map(|(i, &j)| cost[i * n + j]).sum());
            });
            assert!((got - best).abs() < 1e-12, "n={n} got {got} best {best}");
        }
    }
    fn permute(p: &mut Vec<usize>, k: usize, f: &mut impl FnMut(&[usize])) {
        if k == p.len() {
            f(p);
            return;
        }
        for i in k..p.len() {
            p.swap(k, i);
            permute(p, k + 1, f);
            p.swap(k, i);
        }
    }
}
