"""EDM diffusion over joint multi-agent trajectories (Karras et al., 2022)."""
