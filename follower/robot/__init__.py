"""The follower arm: simulated (and, by configuration, real) robots that carry the instrument."""
