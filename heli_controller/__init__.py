"""Controllers for the 2-DOF helicopter: the paper's adaptive NN FTC and its baselines."""
