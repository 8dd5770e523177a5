"""Plant model of the 2-DOF helicopter (paper eqs. 1-4), integrators and plant realism."""
