//! The QEMesh model: VAE, occupancy decoder, U-Net, diffusion schedule and samplers.
