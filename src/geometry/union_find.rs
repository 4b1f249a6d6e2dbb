//! Disjoint sets over `u32` ids stored as a parent array (`parent[x] == x` at a root), as
//! the mesh check, the extraction's components and the outer-surface filter use them.

/// The root of `x`'s set, halving the path on the way (every node visited then points to
/// its grandparent), which keeps later finds short without a rank array.
#[inline]
pub fn find_root(parent: &mut [u32], mut x: u32) -> u32 {
    while parent[x as usize] != x {
        parent[x as usize] = parent[parent[x as usize] as usize];
        x = parent[x as usize];
    }
    x
}

#[cfg(test)]
mod tests {
    use super::find_root;

    #[test]
    fn roots_and_path_halving() {
        // chain 4 → 3 → 2 → 1 → 0, and a separate root 5
        let mut parent = vec![0, 0, 1, 2, 3, 5];
        assert_eq!(find_root(&mut parent, 4), 0);
        assert_eq!(find_root(&mut parent, 5), 5);
        // 4 and 2 were halved to their grandparents
        assert_eq!(parent, vec![0, 0, 0, 2, 2, 5]);
        assert_eq!(find_root(&mut parent, 3), 0);
    }
}
