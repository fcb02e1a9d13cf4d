"""Pipeline stages the demo and the experiments compose: synth, prep, train, predict, score, with done-markers."""
