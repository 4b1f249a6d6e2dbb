//! Evaluation: point clouds, CD / EMD / LFD distances, MMD / COV / 1-NNA / JSD, mesh-quality rates, reports.
