"""`imr demo`: the whole pipeline on the synthetic AV2 world, and its report."""
