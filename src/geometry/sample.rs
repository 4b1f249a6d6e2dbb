//! Area-weighted, seeded surface sampling with face normals.
use super::{Mesh, Rng};
use glam::DVec3;

#[derive(Clone, Debug, Default)]
pub struct SurfaceSamples {
    pub points: Vec<DVec3>,
    /// Unit face normal of the face each point lies on.
    pub normals: Vec<DVec3>,
    /// Index of the face each point lies on.
    pub faces: Vec<u32>,
}

/// Sample `count` points uniformly by area. Degenerate faces (zero area) are never picked;
/// a mesh with zero total area yields no samples. Runs on every core (see
/// [`sample_surface_on`]).
pub fn sample_surface(mesh: &Mesh, count: usize, rng: &mut Rng) -> SurfaceSamples {
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    sample_surface_on(mesh, count, rng, threads)
}

/// Samples per thread below which [`sample_surface_on`] samples on one thread.
const SAMPLES_PER_THREAD: usize = 16384;

/// [`sample_surface`] on up to `threads` threads. Each sample reads three draws of `rng`
/// in turn; the generator is stepped over each range's draws once (cheap) to give every
/// thread its range's starting state, so the samples and the generator's final state do
/// not depend on the thread count.
pub fn sample_surface_on(
    mesh: &Mesh,
    count: usize,
    rng: &mut Rng,
    threads: usize,
) -> SurfaceSamples {
    let mut cdf = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0;
    for t in 0..mesh.triangles.len() {
        let a = mesh.face_area(t);
        total += if a.is_finite() { a } else { 0.0 };
        cdf.push(total);
    }
    if !(total > 0.0) {
        return SurfaceSamples::default();
    }
    // every thread fills its own range of the output (no per-thread buffers to join)
    let mut out = SurfaceSamples {
        points: vec![DVec3::ZERO; count],
        normals: vec![DVec3::ZERO; count],
        faces: vec![0; count],
    };
    let sample = |points: &mut [DVec3], normals: &mut [DVec3], faces: &mut [u32], rng: &mut Rng| {
        for ((point, normal), face) in points.iter_mut().zip(normals).zip(faces) {
            let r = rng.f64() * total;
            let t = cdf.partition_point(|&c| c <= r).min(cdf.len() - 1);
            let [a, b, c] = mesh.triangle(t);
            let (mut u, mut v) = (rng.f64(), rng.f64());
            if u + v > 1.0 {
                u = 1.0 - u;
                v = 1.0 - v;
            }
            *point = a + (b - a) * u + (c - a) * v;
            *normal = (b - a).cross(c - a).normalize_or_zero();
            *face = t as u32;
        }
    };
    let threads = threads.clamp(1, count.div_ceil(SAMPLES_PER_THREAD).max(1));
    if threads == 1 {
        sample(&mut out.points, &mut out.normals, &mut out.faces, rng);
        return out;
    }
    let chunk = count.div_ceil(threads);
    let mut starts = Vec::with_capacity(threads);
    for k in 0..threads {
        starts.push(rng.clone());
        for _ in 0..3 * (((k + 1) * chunk).min(count) - k * chunk) {
            rng.next_u64();
        }
    }
    std::thread::scope(|scope| {
        let sample = &sample;
        let mut parts = out
            .points
            .chunks_mut(chunk)
            .zip(out.normals.chunks_mut(chunk))
            .zip(out.faces.chunks_mut(chunk))
            .zip(starts);
        let first = parts.next();
        for (((p, n), f), mut start) in parts {
            scope.spawn(move || sample(p, n, f, &mut start));
        }
        if let Some((((p, n), f), mut start)) = first {
            sample(p, n, f, &mut start);
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn samples_follow_area_and_are_seeded() {
        // two unit-height triangles, the second with 3x the area
        let m = Mesh::new(
            vec![
                DVec3::ZERO,
                DVec3::X,
                DVec3::Y,
                DVec3::new(10.0, 0.0, 0.0),
                DVec3::new(13.0, 0.0, 0.0),
                DVec3::new(10.0, 1.0, 0.0),
            ],
            vec![[0, 1, 2], [3, 4, 5]],
        );
        let s = sample_surface(&m, 4000, &mut Rng::new(1));
        let second = s.faces.iter().filter(|&&f| f == 1).count() as f64 / 4000.0;
        assert!((second - 0.75).abs() < 0.03, "{second}");
        assert!(s.normals.iter().all(|n| (*n - DVec3::Z).length() < 1e-12));
        let s2 = sample_surface(&m, 4000, &mut Rng::new(1));
        assert_eq!(s.points, s2.points);
    }

    /// The samples and the generator's final state are the same on any thread count.
    #[test]
    fn sampling_is_the_same_on_any_thread_count() {
        let m =
            crate::geometry::primitives::ellipsoid(DVec3::ZERO, DVec3::new(0.5, 0.4, 0.3), 10, 20);
        let count = 3 * SAMPLES_PER_THREAD + 101;
        let run = |threads| {
            let mut rng = Rng::new(2);
            let s = sample_surface_on(&m, count, &mut rng, threads);
            (s.points, s.normals, s.faces, rng.next_u64())
        };
        let serial = run(1);
        assert_eq!(serial.0.len(), count);
        for threads in [2, 3, 5] {
            assert!(run(threads) == serial, "{threads} threads");
        }
    }
}
