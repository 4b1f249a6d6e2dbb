//! PoNQ: QEM utilities, ground-truth fit, 3D Delaunay, max-flow, watertight extraction, manifold repair, mesh checks. CPU only.
