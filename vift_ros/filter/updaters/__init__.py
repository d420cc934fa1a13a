"""One module per measurement of the filter: the car's non-holonomic constraint, the zero-velocity update, the
forward speed of a learned cue or a visual network, and the road plane's metric speed."""
