"""``robot eval``: the perception stages measured on real data and on simulated drives."""
