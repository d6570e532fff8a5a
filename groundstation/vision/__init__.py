"""Camera sources and the roof-tag tracker: images and geometry, no planners."""
