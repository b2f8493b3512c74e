"""Scripts for real runs: the grid of the paper's experiments (reproduce), its figures, GPU sessions."""
