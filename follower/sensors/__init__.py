"""Force/torque sensors between the arm and the instrument: simulated and real backends."""
