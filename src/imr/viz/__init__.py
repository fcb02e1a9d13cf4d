"""Figures: a scene with its predictions (`imr.viz.scene`) over its map (`imr.viz.map`)."""
